//! Which kernels compute the policy's products and reductions, and with which instruction set.
//!
//! Every choice gives the same bits; they exist so that one machine can show it. The products
//! ([`crate::policy::ops`]) are defined as a fixed-order sum — per block of 512 inner indices
//! one fused multiply-add chain in index order from zero, the blocks added in order — and the
//! row reductions as sums over a fixed number of lanes combined in a fixed order. The
//! portable reference kernels compute exactly that, vectorised across output columns or over
//! the fixed lanes only, so a wider vector never changes the order of any output's operations;
//! compiled for the baseline instruction set they are scalar code whose only primitive beyond
//! `+` and `*` is `f32::mul_add` (correctly rounded everywhere), hence CPU-independent by
//! construction. The default lets gemm compute the bigger products, each call at most 512 deep,
//! where gemm's micro-kernel computes that same chain whatever its instruction set and cache
//! sizes. So a machine on which the default equals the reference forced onto every instruction
//! set it has shows the default computes the CPU-independent bits there.
//!
//! The choice is `DRFSEARCH_KERNELS` (read once per process): `gemm` (the default), `scalar`,
//! `avx2` or `avx512` (x86-64 only, where the CPU has it). A forced choice sends every product
//! to the reference kernel and compiles every kernel for that instruction set: slower (scalar
//! calls libm's `fmaf` for every multiply-add), for checks. Tests set it per thread with
//! [`with_kernels`].

use std::cell::Cell;
use std::sync::OnceLock;

/// The environment variable that picks the kernels of a process.
pub const KERNELS_VAR: &str = "DRFSEARCH_KERNELS";

/// Which kernels run (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernels {
    /// gemm for products big enough to pay for a call, the reference kernel for the rest, and
    /// every kernel compiled for the best instruction set of this CPU.
    Gemm,
    /// The reference kernel for every product, every kernel compiled for the baseline
    /// instruction set (SSE2 on x86-64).
    Scalar,
    /// The reference kernel for every product, every kernel compiled for AVX2 and FMA.
    Avx2,
    /// The reference kernel for every product, every kernel compiled for AVX-512.
    Avx512,
}

/// A `DRFSEARCH_KERNELS` value that names no choice, or one this CPU cannot run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{KERNELS_VAR}={value}: {reason}")]
pub struct KernelsError {
    pub value: String,
    pub reason: String,
}

impl std::str::FromStr for Kernels {
    type Err = KernelsError;

    /// Parses a choice and checks that this CPU can run it.
    fn from_str(s: &str) -> Result<Self, KernelsError> {
        let k = match s.trim() {
            "gemm" => Kernels::Gemm,
            "scalar" => Kernels::Scalar,
            "avx2" => Kernels::Avx2,
            "avx512" => Kernels::Avx512,
            other => {
                return Err(KernelsError {
                    value: other.to_string(),
                    reason: "expected gemm, scalar, avx2 or avx512".to_string(),
                });
            }
        };
        if !k.is_supported() {
            return Err(KernelsError {
                value: s.to_string(),
                reason: "this CPU does not have that instruction set".to_string(),
            });
        }
        Ok(k)
    }
}

impl Kernels {
    pub const ALL: [Kernels; 4] = [
        Kernels::Gemm,
        Kernels::Scalar,
        Kernels::Avx2,
        Kernels::Avx512,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            Kernels::Gemm => "gemm",
            Kernels::Scalar => "scalar",
            Kernels::Avx2 => "avx2",
            Kernels::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run the choice.
    pub fn is_supported(&self) -> bool {
        match self {
            Kernels::Gemm | Kernels::Scalar => true,
            Kernels::Avx2 | Kernels::Avx512 => arch(*self).is_some(),
        }
    }

    /// The choices this CPU can run, the default first.
    pub fn supported() -> Vec<Kernels> {
        Self::ALL.into_iter().filter(|k| k.is_supported()).collect()
    }

    /// Whether every product goes to the reference kernel.
    pub(crate) fn forced(&self) -> bool {
        *self != Kernels::Gemm
    }

    /// The choice in effect on this thread: [`with_kernels`]'s, else the process's
    /// (`DRFSEARCH_KERNELS`, default `gemm`).
    pub fn current() -> Result<Kernels, KernelsError> {
        match OVERRIDE.with(Cell::get) {
            Some(k) => Ok(k),
            None => process_default(),
        }
    }
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The process's choice: `DRFSEARCH_KERNELS`, read once.
pub fn process_default() -> Result<Kernels, KernelsError> {
    static DEFAULT: OnceLock<Result<Kernels, KernelsError>> = OnceLock::new();
    DEFAULT
        .get_or_init(|| {
            let chosen = match std::env::var(KERNELS_VAR) {
                Ok(v) if !v.trim().is_empty() => v.parse(),
                _ => Ok(Kernels::Gemm),
            };
            if let Ok(k) = chosen
                && k.forced()
            {
                tracing::warn!(
                    "{KERNELS_VAR}={k}: every product of the policy runs on the reference kernel, \
                     every kernel compiled for {k} (the same bits as the default, slower)"
                );
            }
            chosen
        })
        .clone()
}

thread_local! {
    static OVERRIDE: Cell<Option<Kernels>> = const { Cell::new(None) };
}

/// Runs `f` with `kernels` in effect on this thread (then restores the previous choice, also
/// when `f` panics). Work `f` hands to other threads keeps their own choice, except the
/// policy's own thread pool, which takes its caller's. Errors if this CPU cannot run `kernels`.
pub fn with_kernels<R>(kernels: Kernels, f: impl FnOnce() -> R) -> Result<R, KernelsError> {
    if !kernels.is_supported() {
        return Err(KernelsError {
            value: kernels.to_string(),
            reason: "this CPU does not have that instruction set".to_string(),
        });
    }
    Ok(scoped(kernels, f))
}

/// [`with_kernels`] for a choice known to run here (the caller's own, handed to a pool).
pub(crate) fn scoped<R>(kernels: Kernels, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Kernels>);
    impl Drop for Restore {
        fn drop(&mut self) {
            OVERRIDE.with(|o| o.set(self.0));
        }
    }
    let _restore = Restore(OVERRIDE.with(|o| o.replace(Some(kernels))));
    f()
}

/// The instruction set a choice compiles the kernels for (`None`: not on this CPU).
fn arch(kernels: Kernels) -> Option<pulp::Arch> {
    match kernels {
        Kernels::Gemm => Some(pulp::Arch::new()),
        Kernels::Scalar => Some(pulp::Arch::Scalar),
        #[cfg(target_arch = "x86_64")]
        Kernels::Avx2 => pulp::x86::V3::try_new().map(pulp::Arch::V3),
        #[cfg(target_arch = "x86_64")]
        Kernels::Avx512 => pulp::x86::V4::try_new().map(pulp::Arch::V4),
        #[cfg(not(target_arch = "x86_64"))]
        Kernels::Avx2 | Kernels::Avx512 => None,
    }
}

/// Runs `f` compiled for the instruction set of the current choice (the best of this CPU by
/// default): the kernels' plain loops, inlined into it, vectorise to its width. Their results
/// do not depend on it: nothing is reassociated, lane sums keep their fixed order.
#[inline(always)]
pub(crate) fn simd<R>(f: impl FnOnce() -> R) -> candle_core::Result<R> {
    let kernels = Kernels::current().map_err(candle_core::Error::wrap)?;
    match arch(kernels) {
        Some(a) => Ok(a.dispatch(f)),
        None => Err(candle_core::Error::wrap(KernelsError {
            value: kernels.to_string(),
            reason: "this CPU does not have that instruction set".to_string(),
        })),
    }
}

/// Lanes of the row reductions: a fixed number, so that no result depends on the vector width.
pub(crate) const LANES: usize = 16;

/// Sum of `x` in [`LANES`] interleaved partial sums, combined in a fixed order.
#[inline(always)]
pub(crate) fn lane_sum(x: &[f32]) -> f32 {
    lane_sum_of(x, |v| v)
}

/// Sum of squares of `x`, like [`lane_sum`].
#[inline(always)]
pub(crate) fn lane_sum_sq(x: &[f32]) -> f32 {
    lane_sum_of(x, |v| v * v)
}

/// Sum of `f` over `x`, like [`lane_sum`].
#[inline(always)]
fn lane_sum_of(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    let mut s = 0f32;
    for &v in it.remainder() {
        s += f(v);
    }
    acc.iter().fold(0f32, |t, &a| t + a) + s
}

/// Dot product of `a` and `b`, like [`lane_sum`].
#[inline(always)]
pub(crate) fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut ia = a.chunks_exact(LANES);
    let mut ib = b.chunks_exact(LANES);
    for (x, y) in (&mut ia).zip(&mut ib) {
        for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
            *s += u * v;
        }
    }
    let mut s = 0f32;
    for (&u, &v) in ia.remainder().iter().zip(ib.remainder()) {
        s += u * v;
    }
    acc.iter().fold(0f32, |t, &a| t + a) + s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_reductions_match_plain_sums_on_exact_values() {
        let x: Vec<f32> = (0..37).map(|i| i as f32).collect();
        assert_eq!(lane_sum(&x), (0..37).sum::<i32>() as f32);
        assert_eq!(lane_sum_sq(&x), (0..37).map(|i| i * i).sum::<i32>() as f32);
        assert_eq!(lane_dot(&x, &x), lane_sum_sq(&x));
    }

    #[test]
    fn choices_parse_and_the_override_is_scoped_to_the_thread() {
        assert_eq!("gemm".parse::<Kernels>(), Ok(Kernels::Gemm));
        assert_eq!(" scalar ".parse::<Kernels>(), Ok(Kernels::Scalar));
        let err = "sse9".parse::<Kernels>().expect_err("unknown");
        assert!(err.to_string().contains("DRFSEARCH_KERNELS=sse9"), "{err}");
        for k in Kernels::ALL {
            assert_eq!(k.as_str().parse::<Kernels>().is_ok(), k.is_supported());
        }
        let supported = Kernels::supported();
        assert_eq!(supported[0], Kernels::Gemm);
        assert!(supported.contains(&Kernels::Scalar));

        let outer = Kernels::current().expect("default");
        let inner = with_kernels(Kernels::Scalar, || {
            let other = std::thread::spawn(|| Kernels::current().expect("other thread"));
            (Kernels::current(), other.join().expect("join"))
        })
        .expect("scalar runs everywhere");
        assert_eq!(inner, (Ok(Kernels::Scalar), outer));
        assert_eq!(Kernels::current(), Ok(outer), "restored");
        let caught = std::panic::catch_unwind(|| {
            let _ = with_kernels(Kernels::Scalar, || panic!("inside"));
        });
        assert!(caught.is_err());
        assert_eq!(Kernels::current(), Ok(outer), "restored after a panic");
    }
}
