//! The instruction sets of the vectorised paths, as a token only detection can create.
//!
//! Every SIMD kernel of the crate (the real-time product, the mirror surfaces, the diffractive
//! sensor, the Poisson read-out, the vectorised `ln` and `sin_cos`) takes an [`Isa`] and runs the
//! code compiled for it. Calling code compiled for an instruction set the CPU lacks is undefined
//! behaviour, so an `Isa` is made only by [`Isa::detect`], by [`Isa::supported`] (a forced,
//! lower set, checked against the CPU: the tests' and benchmarks' switch) or as
//! [`Isa::BASELINE`], which every x86-64 CPU has. Holding one is the proof the `unsafe` dispatch
//! sites rely on.

use crate::{Error, Result};

/// Which code an [`Isa`] selects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IsaKind {
    /// AVX-512F and BW with FMA (the real-time kernel's zmm code; the others run their AVX2 code).
    Avx512,
    /// AVX2 with FMA.
    Avx2,
    /// Whatever the crate was compiled for (SSE2 on baseline x86-64).
    Baseline,
}

/// An instruction set this CPU has: see the [module documentation](self).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Isa(IsaKind);

impl Isa {
    /// The baseline the crate was compiled for: always available.
    pub const BASELINE: Isa = Isa(IsaKind::Baseline);

    /// The best instruction set this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa(IsaKind::Avx512);
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa(IsaKind::Avx2);
            }
        }
        Isa::BASELINE
    }

    /// `kind` if this CPU has it (`Baseline` always), else an error naming `what`.
    pub fn supported(kind: IsaKind, what: &str) -> Result<Isa> {
        let best = Isa::detect().0;
        let ok = match kind {
            IsaKind::Baseline => true,
            IsaKind::Avx2 => best != IsaKind::Baseline,
            IsaKind::Avx512 => best == IsaKind::Avx512,
        };
        if !ok {
            return Err(Error::invalid(
                what,
                Isa(kind).name(),
                format!("this CPU supports at most {}", Isa(best).name()),
            ));
        }
        Ok(Isa(kind))
    }

    /// Every instruction set this CPU has, baseline first: the paths a test compares.
    pub fn available() -> Vec<Isa> {
        [IsaKind::Baseline, IsaKind::Avx2, IsaKind::Avx512]
            .into_iter()
            .filter_map(|k| Isa::supported(k, "").ok())
            .collect()
    }

    /// Which code this selects.
    pub fn kind(self) -> IsaKind {
        self.0
    }

    /// The name used in reports.
    pub fn name(self) -> &'static str {
        match self.0 {
            IsaKind::Avx512 => "avx512",
            IsaKind::Avx2 => "avx2",
            IsaKind::Baseline => "baseline",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_what_the_cpu_has_is_handed_out() {
        let best = Isa::detect();
        assert_eq!(Isa::available().first(), Some(&Isa::BASELINE));
        assert_eq!(Isa::available().last(), Some(&best));
        for k in [IsaKind::Baseline, IsaKind::Avx2, IsaKind::Avx512] {
            match Isa::supported(k, "--isa") {
                Ok(isa) => assert!(Isa::available().contains(&isa)),
                Err(e) => assert!(e.to_string().contains("at most"), "{e}"),
            }
        }
    }
}
