//! Which vector instructions the CPU kernels use: the widest this CPU has, capped by the
//! environment variable `ACT_RS_MAX_ISA` (`avx512`, `avx2`, `sse` or `generic`), so that an
//! AVX-512 machine can measure what an AVX2-only robot computer would run. Every dispatch of
//! ours reads [`isa`]: the gemm wrapper ([`super::gemm`]), the Winograd transforms, the streamed
//! linears and the dropout hash.
//!
//! burn-flex's own elementwise kernels (the ops no kernel here replaces) keep their own
//! detection; `sse` and `generic` both run the gemm crate's portable kernel.

use std::fmt;
use std::sync::OnceLock;

/// The environment variable that caps the instruction set.
pub const MAX_ISA_ENV: &str = "ACT_RS_MAX_ISA";

/// An instruction set level, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// No vector code of ours (the compiler's baseline for the target).
    Generic,
    /// x86-64's baseline SSE2: our kernels' portable paths, the gemm crate's portable kernel.
    Sse,
    /// AVX2 with FMA: 8 f32 lanes, 16 vector registers.
    Avx2,
    /// AVX-512F (with DQ where the dropout hash uses it): 16 f32 lanes, 32 registers.
    Avx512,
}

impl Isa {
    /// The name `ACT_RS_MAX_ISA` takes and the bench JSONs record.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Generic => "generic",
            Isa::Sse => "sse",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// f32 lanes of one vector register.
    pub fn f32_lanes(self) -> usize {
        match self {
            Isa::Generic => 1,
            Isa::Sse => 4,
            Isa::Avx2 => 8,
            Isa::Avx512 => 16,
        }
    }

    fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "avx512" | "avx-512" | "avx512f" => Some(Isa::Avx512),
            "avx2" => Some(Isa::Avx2),
            "sse" | "sse2" => Some(Isa::Sse),
            "generic" | "scalar" | "none" => Some(Isa::Generic),
            _ => None,
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The widest level this CPU runs.
pub fn detected() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512dq")
        {
            return Isa::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Isa::Avx2;
        }
        Isa::Sse
    }
    #[cfg(not(target_arch = "x86_64"))]
    Isa::Generic
}

/// `ACT_RS_MAX_ISA`'s cap, or `None` when it is unset or empty; an error names the value and the
/// values allowed.
pub fn env_cap() -> Result<Option<Isa>, String> {
    match std::env::var(MAX_ISA_ENV) {
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => Isa::parse(&v).map(Some).ok_or_else(|| {
            format!("{MAX_ISA_ENV}={v:?}: expected one of avx512, avx2, sse, generic")
        }),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(v)) => Err(format!(
            "{MAX_ISA_ENV}={v:?}: expected one of avx512, avx2, sse, generic"
        )),
    }
}

/// The level the kernels use: [`detected`], capped by `ACT_RS_MAX_ISA`. Read once per process;
/// a value that does not parse is reported once (the binaries reject it before this is read,
/// through [`check_env`]) and ignored.
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| match env_cap() {
        Ok(cap) => cap.map_or(detected(), |c| c.min(detected())),
        Err(e) => {
            tracing::warn!("{e}; using {}", detected());
            detected()
        }
    })
}

/// `ACT_RS_MAX_ISA` checked: the level in use, or an error naming the bad value.
pub fn check_env() -> Result<Isa, String> {
    env_cap()?;
    Ok(isa())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_order_narrowest_first() {
        for isa in [Isa::Generic, Isa::Sse, Isa::Avx2, Isa::Avx512] {
            assert_eq!(Isa::parse(isa.name()), Some(isa));
        }
        assert_eq!(Isa::parse(" AVX2 "), Some(Isa::Avx2));
        assert_eq!(Isa::parse("avx3"), None);
        assert!(Isa::Generic < Isa::Sse && Isa::Sse < Isa::Avx2 && Isa::Avx2 < Isa::Avx512);
        assert!(isa() <= detected());
    }
}
