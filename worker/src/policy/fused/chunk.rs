//! [`Chunk`]: a run of consecutive elements of a level-packed batch, the unit the point-row
//! kernels work on, sized so that a chunk's matrices stay in cache between two GEMMs.

/// One chunk of elements of a batch: elements `start..end` of the packed order
/// ([`crate::policy::features::ModelInputs::levels`]). Its rows, taken level by level, are a
/// contiguous slice of every level of the batch, and are stored the same way (level-major) in
/// the chunk's own matrices: `levels[p]` = the chunk's elements with more than `p` points.
#[derive(Debug, Clone)]
pub(crate) struct Chunk {
    pub(crate) start: usize,
    pub(crate) end: usize,
    pub(crate) levels: Vec<usize>,
}

impl Chunk {
    pub(crate) fn rows(&self) -> usize {
        self.levels.iter().sum()
    }

    pub(crate) fn elements(&self) -> usize {
        self.end - self.start
    }

    /// Splits the batch's elements (with `levels` as in `ModelInputs`) into consecutive chunks
    /// of at most `max_rows` rows each (or one element, if it alone has more).
    pub(crate) fn plan(levels: &[usize], max_rows: usize) -> Vec<Chunk> {
        let e = levels.first().copied().unwrap_or(0);
        // Points of element i: the levels it appears in (levels are non-increasing).
        let count = |i: usize| levels.partition_point(|&l| l > i);
        let mut chunks = Vec::new();
        let (mut start, mut rows) = (0, 0);
        for i in 0..e {
            let c = count(i);
            if rows + c > max_rows && i > start {
                chunks.push(Self::new(levels, start, i));
                (start, rows) = (i, 0);
            }
            rows += c;
        }
        if e > start {
            chunks.push(Self::new(levels, start, e));
        }
        chunks
    }

    fn new(levels: &[usize], start: usize, end: usize) -> Self {
        let levels = levels
            .iter()
            .map(|&l| l.min(end).saturating_sub(start))
            .take_while(|&c| c > 0)
            .collect();
        Self { start, end, levels }
    }

    /// Calls `f(row, level, element)` for the chunk's rows in order: `row` counts the chunk's
    /// rows, `level` is the point index within the element (after the packing's compaction) and
    /// `element` the chunk-local element index.
    #[inline(always)]
    pub(super) fn for_each_row(&self, mut f: impl FnMut(usize, usize, usize)) {
        let mut row = 0;
        for (p, &c) in self.levels.iter().enumerate() {
            for j in 0..c {
                f(row, p, j);
                row += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::fused::max_into;

    /// The per-element max over the rows of a whole level-packed batch: the reference for the
    /// chunked maxima in the tests.
    #[cfg(test)]
    fn segment_max_into(x: &[f32], d: usize, levels: &[usize], out: &mut [f32]) {
        let e = levels.first().copied().unwrap_or(0);
        out[..e * d].copy_from_slice(&x[..e * d]);
        let mut row = e;
        for &c in levels.iter().skip(1) {
            for j in 0..c {
                max_into(
                    &mut out[j * d..(j + 1) * d],
                    &x[(row + j) * d..(row + j + 1) * d],
                );
            }
            row += c;
        }
    }

    #[test]
    fn chunks_cover_every_element_and_row_once() {
        // 3 routes of 5 points, 4 agents of 2, 5 egos of 1 (levels as `pack` makes them).
        let levels = [12, 7, 3, 3, 3];
        for max_rows in [1, 4, 6, 10, 100] {
            let chunks = Chunk::plan(&levels, max_rows);
            assert_eq!(chunks.first().map(|c| c.start), Some(0));
            assert_eq!(chunks.last().map(|c| c.end), Some(12));
            assert!(chunks.windows(2).all(|w| w[0].end == w[1].start));
            let rows: usize = chunks.iter().map(Chunk::rows).sum();
            assert_eq!(rows, levels.iter().sum::<usize>());
            for c in &chunks {
                assert!(c.rows() <= max_rows.max(5), "{c:?}");
                assert!(c.levels.windows(2).all(|w| w[0] >= w[1]));
                assert_eq!(c.levels[0], c.elements());
            }
        }
        assert_eq!(Chunk::plan(&levels, 100).len(), 1);
        assert!(Chunk::plan(&[], 10).is_empty());
    }

    #[test]
    fn chunked_maxima_equal_the_whole_batch_maxima() {
        let levels = [12, 7, 3, 3, 3];
        let d = 3;
        let n: usize = levels.iter().sum();
        let x: Vec<f32> = (0..n * d).map(|i| ((i * 37) % 23) as f32 - 11.0).collect();
        let mut whole = vec![0f32; 12 * d];
        segment_max_into(&x, d, &levels, &mut whole);
        let mut offsets = vec![0];
        for &l in &levels {
            offsets.push(offsets.last().copied().unwrap_or(0) + l);
        }
        for c in Chunk::plan(&levels, 6) {
            let mut m = vec![f32::NEG_INFINITY; c.elements() * d];
            c.for_each_row(
                #[inline(always)]
                |_, p, j| {
                    let g = offsets[p] + c.start + j;
                    max_into(&mut m[j * d..(j + 1) * d], &x[g * d..(g + 1) * d]);
                },
            );
            assert_eq!(m, whole[c.start * d..c.end * d]);
        }
    }
}
