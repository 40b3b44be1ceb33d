//! A small blosc-1 frame codec: exactly the subset numcodecs writes for the Lyft dataset.
//!
//! The C library is not needed for this: a blosc-1 frame is a 16-byte header, one start offset
//! per block, and per block (or per "split" of a block) a `u32` compressed size followed by a
//! raw LZ4 block, or the bytes stored as they are when the compressed size equals the block
//! size. Blocks are byte-shuffled with `typesize` = the record size. LZ4 itself is done by the
//! maintained `lz4_flex` crate with checked (safe) decoding. Every size read from the frame is
//! checked before it is used, so malformed bytes give a [`BloscError`], never a panic or an
//! allocation sized by the input.
//!
//! The encoder writes what numcodecs writes (`cname = lz4`, no split, byte shuffle on or off,
//! memcpy fallback for incompressible data), so its output is readable by any blosc reader.

/// Size of a blosc-1 header.
pub const HEADER_LEN: usize = 16;

const FLAG_SHUFFLE: u8 = 0x01;
const FLAG_MEMCPY: u8 = 0x02;
const FLAG_BITSHUFFLE: u8 = 0x04;
const FLAG_RESERVED: u8 = 0x08;
const FLAG_NOSPLIT: u8 = 0x10;
/// Compressor format code (flag bits 5-7) of LZ4 and LZ4HC.
const FORMAT_LZ4: u8 = 1;
/// Blocks are split into `typesize` streams only for small types (blosc's compatibility rule).
const MAX_SPLITS: usize = 16;
const MIN_BUFFERSIZE: usize = 128;
/// Target block size of the encoder (numcodecs picks about this for clevel 5 with LZ4).
const ENCODE_BLOCKSIZE: usize = 128 * 1024;

/// Why a blosc frame could not be decoded or encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BloscError {
    #[error("frame is {len} bytes, shorter than the 16-byte blosc header")]
    TooShort { len: usize },
    #[error("blosc format version {version} is not supported (expected 1 or 2)")]
    UnsupportedVersion { version: u8 },
    #[error("unsupported blosc feature: {feature}")]
    Unsupported { feature: String },
    #[error("header says the frame is {header} bytes but it is {actual}")]
    LengthMismatch { header: usize, actual: usize },
    #[error("header says {header} uncompressed bytes but the chunk must hold {expected}")]
    UnexpectedSize { header: usize, expected: usize },
    #[error("invalid header: {problem}")]
    BadHeader { problem: String },
    #[error("block {block}: {what} at byte {offset} runs past the end of the {len}-byte frame")]
    Truncated {
        block: usize,
        what: &'static str,
        offset: usize,
        len: usize,
    },
    #[error("block {block}: LZ4 decode failed: {reason}")]
    Lz4 { block: usize, reason: String },
    #[error("block {block}: decoded {actual} bytes, expected {expected}")]
    BlockSize {
        block: usize,
        expected: usize,
        actual: usize,
    },
    #[error("{nbytes} bytes is too large for one blosc-1 frame")]
    TooLarge { nbytes: usize },
}

/// The 16-byte blosc-1 header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    pub version: u8,
    pub versionlz: u8,
    pub flags: u8,
    pub typesize: u8,
    /// Uncompressed size.
    pub nbytes: usize,
    pub blocksize: usize,
    /// Size of the whole frame, header included.
    pub cbytes: usize,
}

impl FrameHeader {
    /// Parses the header of `frame` without checking the rest.
    pub fn parse(frame: &[u8]) -> Result<Self, BloscError> {
        let h: &[u8; HEADER_LEN] = frame
            .get(..HEADER_LEN)
            .and_then(|h| h.try_into().ok())
            .ok_or(BloscError::TooShort { len: frame.len() })?;
        let u32_at = |o: usize| u32::from_le_bytes([h[o], h[o + 1], h[o + 2], h[o + 3]]) as usize;
        Ok(Self {
            version: h[0],
            versionlz: h[1],
            flags: h[2],
            typesize: h[3],
            nbytes: u32_at(4),
            blocksize: u32_at(8),
            cbytes: u32_at(12),
        })
    }

    fn to_bytes(self) -> [u8; HEADER_LEN] {
        let mut h = [0u8; HEADER_LEN];
        h[0] = self.version;
        h[1] = self.versionlz;
        h[2] = self.flags;
        h[3] = self.typesize;
        // Sizes were checked to fit in u32 by the encoder.
        h[4..8].copy_from_slice(&(self.nbytes as u32).to_le_bytes());
        h[8..12].copy_from_slice(&(self.blocksize as u32).to_le_bytes());
        h[12..16].copy_from_slice(&(self.cbytes as u32).to_le_bytes());
        h
    }
}

fn compressor_name(format: u8) -> &'static str {
    match format {
        0 => "blosclz",
        1 => "lz4",
        2 => "snappy",
        3 => "zlib",
        4 => "zstd",
        _ => "unknown",
    }
}

fn read_u32(
    frame: &[u8],
    offset: usize,
    block: usize,
    what: &'static str,
) -> Result<usize, BloscError> {
    frame
        .get(offset..offset.saturating_add(4))
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .ok_or(BloscError::Truncated {
            block,
            what,
            offset,
            len: frame.len(),
        })
}

/// Decodes a whole blosc-1 frame that must hold exactly `expected_nbytes` bytes.
pub fn decode(frame: &[u8], expected_nbytes: usize) -> Result<Vec<u8>, BloscError> {
    let f = Frame::parse(frame, expected_nbytes)?;
    let mut out = vec![0u8; f.nbytes()];
    let mut tmp = Vec::new();
    for block in 0..f.nblocks() {
        let range = f.block_range(block);
        f.decode_block(block, &mut out[range], &mut tmp)?;
    }
    Ok(out)
}

/// A blosc-1 frame whose header has been checked, decodable block by block (blocks are
/// independent, so a reader that needs a few records decodes only the blocks holding them).
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    data: &'a [u8],
    header: FrameHeader,
    typesize: usize,
    nblocks: usize,
}

impl<'a> Frame<'a> {
    /// Checks the header of `data`, which must decode to exactly `expected_nbytes` bytes.
    pub fn parse(data: &'a [u8], expected_nbytes: usize) -> Result<Self, BloscError> {
        let h = FrameHeader::parse(data)?;
        if !(1..=2).contains(&h.version) {
            return Err(BloscError::UnsupportedVersion { version: h.version });
        }
        if h.cbytes != data.len() {
            return Err(BloscError::LengthMismatch {
                header: h.cbytes,
                actual: data.len(),
            });
        }
        if h.nbytes != expected_nbytes {
            return Err(BloscError::UnexpectedSize {
                header: h.nbytes,
                expected: expected_nbytes,
            });
        }
        if h.flags & FLAG_RESERVED != 0 {
            return Err(BloscError::Unsupported {
                feature: "reserved flag bit 3".into(),
            });
        }
        let typesize = usize::from(h.typesize).max(1);
        if h.flags & FLAG_MEMCPY != 0 {
            if data.len() != HEADER_LEN + h.nbytes {
                return Err(BloscError::LengthMismatch {
                    header: HEADER_LEN + h.nbytes,
                    actual: data.len(),
                });
            }
            // Stored as it is: treat it as blocks of the header's block size (or one block).
            let blocksize = if h.blocksize == 0 {
                h.nbytes.max(1)
            } else {
                h.blocksize
            };
            let header = FrameHeader { blocksize, ..h };
            return Ok(Self {
                data,
                header,
                typesize,
                nblocks: h.nbytes.div_ceil(blocksize),
            });
        }
        if h.flags & FLAG_BITSHUFFLE != 0 {
            return Err(BloscError::Unsupported {
                feature: "bit shuffle".into(),
            });
        }
        let format = h.flags >> 5;
        if format != FORMAT_LZ4 {
            return Err(BloscError::Unsupported {
                feature: format!("compressor {} (format {format})", compressor_name(format)),
            });
        }
        if h.nbytes == 0 {
            return Ok(Self {
                data,
                header: h,
                typesize,
                nblocks: 0,
            });
        }
        if h.blocksize == 0 || h.blocksize > h.nbytes {
            return Err(BloscError::BadHeader {
                problem: format!("block size {} for {} bytes", h.blocksize, h.nbytes),
            });
        }
        let nblocks = h.nbytes.div_ceil(h.blocksize);
        if HEADER_LEN + 4 * nblocks > data.len() {
            return Err(BloscError::Truncated {
                block: 0,
                what: "block offset table",
                offset: HEADER_LEN,
                len: data.len(),
            });
        }
        Ok(Self {
            data,
            header: h,
            typesize,
            nblocks,
        })
    }

    pub fn header(&self) -> FrameHeader {
        self.header
    }

    /// Uncompressed size.
    pub fn nbytes(&self) -> usize {
        self.header.nbytes
    }

    pub fn nblocks(&self) -> usize {
        self.nblocks
    }

    /// Byte range of block `block` in the uncompressed data (empty past the last block).
    pub fn block_range(&self, block: usize) -> std::ops::Range<usize> {
        let start = block
            .saturating_mul(self.header.blocksize)
            .min(self.header.nbytes);
        let end = start
            .saturating_add(self.header.blocksize)
            .min(self.header.nbytes);
        start..end
    }

    /// Blocks holding any of the uncompressed bytes `bytes`.
    pub fn blocks_for(&self, bytes: std::ops::Range<usize>) -> std::ops::Range<usize> {
        if bytes.start >= bytes.end || self.nblocks == 0 {
            return 0..0;
        }
        let bs = self.header.blocksize;
        (bytes.start / bs).min(self.nblocks)..bytes.end.div_ceil(bs).min(self.nblocks)
    }

    /// Decodes block `block` into `dest`, which must be `block_range(block)` long; `tmp` is
    /// scratch space reused between calls.
    pub fn decode_block(
        &self,
        block: usize,
        dest: &mut [u8],
        tmp: &mut Vec<u8>,
    ) -> Result<(), BloscError> {
        let range = self.block_range(block);
        if block >= self.nblocks || dest.len() != range.len() {
            return Err(BloscError::BadHeader {
                problem: format!(
                    "block {block} of {} requested into {} bytes",
                    self.nblocks,
                    dest.len()
                ),
            });
        }
        let h = &self.header;
        let frame = self.data;
        if h.flags & FLAG_MEMCPY != 0 {
            dest.copy_from_slice(&frame[HEADER_LEN + range.start..HEADER_LEN + range.end]);
            return Ok(());
        }
        let typesize = self.typesize;
        let bsize = dest.len();
        let shuffled = h.flags & FLAG_SHUFFLE != 0 && typesize > 1;
        let is_leftover = bsize < h.blocksize;
        let nsplits = if h.flags & FLAG_NOSPLIT == 0
            && typesize <= MAX_SPLITS
            && h.blocksize / typesize >= MIN_BUFFERSIZE
            && !is_leftover
        {
            typesize
        } else {
            1
        };
        if !bsize.is_multiple_of(nsplits) {
            return Err(BloscError::BadHeader {
                problem: format!("block size {bsize} is not a multiple of {nsplits} splits"),
            });
        }
        let neblock = bsize / nsplits;
        let bstarts_end = HEADER_LEN + 4 * self.nblocks;
        let mut pos = read_u32(frame, HEADER_LEN + 4 * block, block, "block offset")?;
        if pos < bstarts_end {
            return Err(BloscError::BadHeader {
                problem: format!("block {block} starts at {pos}, inside the offset table"),
            });
        }
        if shuffled {
            tmp.resize(bsize, 0);
        }
        let target: &mut [u8] = if shuffled {
            &mut tmp[..bsize]
        } else {
            &mut *dest
        };
        for split in target.chunks_mut(neblock) {
            let csize = read_u32(frame, pos, block, "compressed size")?;
            pos += 4;
            let src = frame
                .get(pos..pos.saturating_add(csize))
                .ok_or(BloscError::Truncated {
                    block,
                    what: "compressed stream",
                    offset: pos,
                    len: frame.len(),
                })?;
            pos += csize;
            if csize == neblock {
                split.copy_from_slice(src);
            } else {
                let n =
                    lz4_flex::block::decompress_into(src, split).map_err(|e| BloscError::Lz4 {
                        block,
                        reason: e.to_string(),
                    })?;
                if n != neblock {
                    return Err(BloscError::BlockSize {
                        block,
                        expected: neblock,
                        actual: n,
                    });
                }
            }
        }
        if shuffled {
            unshuffle(typesize, &tmp[..bsize], dest);
        }
        Ok(())
    }
}

/// Byte shuffle of one block: byte `j` of element `i` goes to `j * n + i` (`n` whole elements);
/// trailing bytes that do not fill an element stay where they are.
fn shuffle(typesize: usize, src: &[u8], dest: &mut [u8]) {
    let n = src.len() / typesize;
    let body = n * typesize;
    for (i, elem) in src[..body].chunks_exact(typesize).enumerate() {
        for (j, &b) in elem.iter().enumerate() {
            dest[j * n + i] = b;
        }
    }
    dest[body..].copy_from_slice(&src[body..]);
}

/// Inverse of [`shuffle`]. Works in tiles of [`TILE`] elements so that the `typesize` strided
/// writes of a tile stay in L1 cache (a plain double loop is ~3x slower for 116-byte records).
fn unshuffle(typesize: usize, src: &[u8], dest: &mut [u8]) {
    let n = src.len() / typesize;
    let body = n * typesize;
    let mut i0 = 0;
    while i0 < n {
        let m = TILE.min(n - i0);
        let out = &mut dest[i0 * typesize..(i0 + m) * typesize];
        for j in 0..typesize {
            let plane = &src[j * n + i0..j * n + i0 + m];
            for (elem, &b) in out.chunks_exact_mut(typesize).zip(plane) {
                elem[j] = b;
            }
        }
        i0 += m;
    }
    dest[body..].copy_from_slice(&src[body..]);
}

/// Elements per unshuffle tile.
const TILE: usize = 32;

/// Encodes `data` as one blosc-1 LZ4 frame with elements of `typesize` bytes, byte-shuffled when
/// `shuffle` is set (as numcodecs does with `shuffle = 1`).
pub fn encode(data: &[u8], typesize: usize, shuffle_bytes: bool) -> Result<Vec<u8>, BloscError> {
    let nbytes = data.len();
    if nbytes > i32::MAX as usize - HEADER_LEN {
        return Err(BloscError::TooLarge { nbytes });
    }
    // blosc-1 stores the type size in one byte and treats larger types as bytes.
    let typesize = if (1..=255).contains(&typesize) {
        typesize
    } else {
        1
    };
    let shuffled = shuffle_bytes && typesize > 1;
    let mut blocksize = ENCODE_BLOCKSIZE.min(nbytes);
    if blocksize > typesize {
        blocksize = blocksize / typesize * typesize;
    }
    let mut flags = FLAG_NOSPLIT | (FORMAT_LZ4 << 5);
    if shuffled {
        flags |= FLAG_SHUFFLE;
    }
    let mut header = FrameHeader {
        version: 2,
        versionlz: 1,
        flags,
        typesize: typesize as u8,
        nbytes,
        blocksize,
        cbytes: 0,
    };
    if nbytes == 0 {
        header.cbytes = HEADER_LEN;
        return Ok(header.to_bytes().to_vec());
    }
    let nblocks = nbytes.div_ceil(blocksize);
    let mut out = Vec::with_capacity(nbytes / 2 + HEADER_LEN + 4 * nblocks);
    out.extend_from_slice(&[0u8; HEADER_LEN]);
    out.resize(HEADER_LEN + 4 * nblocks, 0);
    let mut tmp = vec![0u8; blocksize];
    let mut compressed = vec![0u8; lz4_flex::block::get_maximum_output_size(blocksize)];
    for (block, src) in data.chunks(blocksize).enumerate() {
        let start = out.len() as u32;
        out[HEADER_LEN + 4 * block..HEADER_LEN + 4 * block + 4]
            .copy_from_slice(&start.to_le_bytes());
        let input: &[u8] = if shuffled {
            shuffle(typesize, src, &mut tmp[..src.len()]);
            &tmp[..src.len()]
        } else {
            src
        };
        let clen = lz4_flex::block::compress_into(input, &mut compressed).unwrap_or(usize::MAX);
        if clen >= input.len() {
            out.extend_from_slice(&(input.len() as u32).to_le_bytes());
            out.extend_from_slice(input);
        } else {
            out.extend_from_slice(&(clen as u32).to_le_bytes());
            out.extend_from_slice(&compressed[..clen]);
        }
        if out.len() > nbytes + HEADER_LEN {
            break;
        }
    }
    if out.len() > nbytes + HEADER_LEN {
        // Incompressible: blosc stores the data as it is after the header.
        header.flags |= FLAG_MEMCPY;
        out.clear();
        out.extend_from_slice(&[0u8; HEADER_LEN]);
        out.extend_from_slice(data);
    }
    header.cbytes = out.len();
    out[..HEADER_LEN].copy_from_slice(&header.to_bytes());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random bytes (xorshift), so tests need no RNG dependency.
    fn noise(n: usize, seed: u64) -> Vec<u8> {
        let mut x = seed | 1;
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x as u8
            })
            .collect()
    }

    /// Records of `typesize` bytes that compress well: a counter and constant padding.
    fn records(count: usize, typesize: usize) -> Vec<u8> {
        let mut v = vec![0u8; count * typesize];
        for (i, r) in v.chunks_exact_mut(typesize).enumerate() {
            r[..8].copy_from_slice(&(i as u64).to_le_bytes());
            r[typesize - 1] = 7;
        }
        v
    }

    #[test]
    fn shuffle_and_unshuffle_are_inverse_with_trailing_bytes() {
        let src = noise(3 * 116 + 5, 3);
        let mut sh = vec![0u8; src.len()];
        shuffle(116, &src, &mut sh);
        // Byte 1 of element 2 lands at plane 1, position 2.
        assert_eq!(sh[3 + 2], src[2 * 116 + 1]);
        assert_eq!(&sh[348..], &src[348..]);
        let mut back = vec![0u8; src.len()];
        unshuffle(116, &sh, &mut back);
        assert_eq!(back, src);
    }

    #[test]
    fn round_trip_shuffled_multi_block() {
        // 3 full blocks and a leftover block.
        let data = records(4000, 136);
        let frame = encode(&data, 136, true).expect("encode");
        let h = FrameHeader::parse(&frame).expect("header");
        assert_eq!(h.flags, 0x31);
        assert_eq!(h.typesize, 136);
        assert_eq!(h.blocksize % 136, 0);
        assert!(h.nbytes > 3 * h.blocksize);
        assert!(
            frame.len() < data.len() / 4,
            "counter records compress well"
        );
        assert_eq!(decode(&frame, data.len()).expect("decode"), data);
    }

    #[test]
    fn round_trip_unshuffled_and_tiny() {
        for n in [0usize, 1, 7, 200, 300_001] {
            let data = records(n.div_ceil(96).max(1), 96)[..n].to_vec();
            let frame = encode(&data, 96, false).expect("encode");
            assert_eq!(decode(&frame, n).expect("decode"), data, "n = {n}");
        }
    }

    #[test]
    fn incompressible_data_uses_memcpy_frames() {
        let data = noise(50_000, 11);
        let frame = encode(&data, 116, true).expect("encode");
        let h = FrameHeader::parse(&frame).expect("header");
        assert_ne!(h.flags & FLAG_MEMCPY, 0);
        assert_eq!(frame.len(), data.len() + HEADER_LEN);
        assert_eq!(decode(&frame, data.len()).expect("decode"), data);
    }

    #[test]
    fn split_blocks_decode() {
        // Hand-built frame with split streams (typesize 8, one block of 1024 bytes in 8 splits of
        // 128 bytes, the second LZ4-compressed, the others stored as they are): the layout blosc
        // writes when the no-split flag is clear.
        let data = records(128, 8);
        let mut sh = vec![0u8; data.len()];
        shuffle(8, &data, &mut sh);
        let mut frame = FrameHeader {
            version: 2,
            versionlz: 1,
            flags: FLAG_SHUFFLE | (FORMAT_LZ4 << 5),
            typesize: 8,
            nbytes: 1024,
            blocksize: 1024,
            cbytes: 0,
        }
        .to_bytes()
        .to_vec();
        frame.extend_from_slice(&20u32.to_le_bytes());
        for (k, split) in sh.chunks(128).enumerate() {
            if k == 1 {
                // Byte 1 of every counter is zero: compressible.
                let c = lz4_flex::block::compress(split);
                assert!(c.len() < 128);
                frame.extend_from_slice(&(c.len() as u32).to_le_bytes());
                frame.extend_from_slice(&c);
            } else {
                frame.extend_from_slice(&128u32.to_le_bytes());
                frame.extend_from_slice(split);
            }
        }
        let len = frame.len() as u32;
        frame[12..16].copy_from_slice(&len.to_le_bytes());
        assert_eq!(decode(&frame, 1024).expect("decode"), data);
    }

    #[test]
    fn single_blocks_decode_alone() {
        let data = records(5000, 116);
        let frame = encode(&data, 116, true).expect("encode");
        let f = Frame::parse(&frame, data.len()).expect("parse");
        assert!(f.nblocks() >= 4);
        assert_eq!(f.blocks_for(0..1), 0..1);
        assert_eq!(
            f.blocks_for(f.block_range(1).start..f.block_range(2).start + 1),
            1..3
        );
        let last = f.nblocks() - 1;
        let range = f.block_range(last);
        let mut out = vec![0u8; range.len()];
        f.decode_block(last, &mut out, &mut Vec::new())
            .expect("last block");
        assert_eq!(out, data[range]);
        assert!(f.decode_block(last + 1, &mut [], &mut Vec::new()).is_err());
        assert!(
            f.decode_block(0, &mut out, &mut Vec::new()).is_err(),
            "wrong length"
        );
    }

    #[test]
    fn malformed_frames_give_errors() {
        let data = records(2000, 116);
        let frame = encode(&data, 116, true).expect("encode");
        assert!(matches!(
            decode(&frame[..10], data.len()),
            Err(BloscError::TooShort { len: 10 })
        ));
        assert!(matches!(
            decode(&frame[..frame.len() - 1], data.len()),
            Err(BloscError::LengthMismatch { .. })
        ));
        assert!(matches!(
            decode(&frame, data.len() + 1),
            Err(BloscError::UnexpectedSize { .. })
        ));
        let mut bit = frame.clone();
        bit[2] |= FLAG_BITSHUFFLE;
        assert!(matches!(
            decode(&bit, data.len()),
            Err(BloscError::Unsupported { .. })
        ));
        let mut zstd = frame.clone();
        zstd[2] = (zstd[2] & 0x1f) | (4 << 5);
        let err = decode(&zstd, data.len()).expect_err("zstd");
        assert!(err.to_string().contains("zstd"), "{err}");
        let mut ver = frame.clone();
        ver[0] = 9;
        assert!(matches!(
            decode(&ver, data.len()),
            Err(BloscError::UnsupportedVersion { version: 9 })
        ));
        let mut bs = frame.clone();
        bs[8..12].copy_from_slice(&0u32.to_le_bytes());
        assert!(matches!(
            decode(&bs, data.len()),
            Err(BloscError::BadHeader { .. })
        ));
        let mut off = frame.clone();
        off[16..20].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            decode(&off, data.len()),
            Err(BloscError::Truncated { .. })
        ));
    }

    #[test]
    fn corrupted_payload_never_panics() {
        let data = records(3000, 140);
        let frame = encode(&data, 140, true).expect("encode");
        let bstarts = HEADER_LEN
            + 4 * FrameHeader::parse(&frame)
                .expect("h")
                .nbytes
                .div_ceil(FrameHeader::parse(&frame).expect("h").blocksize);
        let mut failures = 0;
        for k in 0..400 {
            let mut bad = frame.clone();
            let noise = noise(4, k + 1);
            let at = bstarts + (k as usize * 7919) % (bad.len() - bstarts);
            bad[at] ^= noise[0] | 1;
            match decode(&bad, data.len()) {
                Ok(out) => assert_eq!(out.len(), data.len()),
                Err(_) => failures += 1,
            }
        }
        assert!(failures > 0, "some corruptions must be detected");
    }
}
