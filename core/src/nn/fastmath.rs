//! Vectorisable elementwise math for the CPU hot paths (GELU, attention's softmax).
//!
//! libm's scalar `expf` cannot be vectorised. This `exp` is a branch-free range reduction
//! plus polynomial that LLVM vectorises: relative error below 3e-7 (tested against
//! `f32::exp`).

const LOG2E: f32 = std::f32::consts::LOG2_E;
const ROUND: f32 = 12_582_912.0;
// ln 2 split so that n * LN2_HI is exact (Cody-Waite range reduction).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// e^x for x in [-87, 88]; inputs outside are clamped (e^-87 ~ 1.6e-38, so a masked
/// logit of -1e9 gives exactly the tiny value and not NaN).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest with the 1.5 * 2^23 trick: plain adds, so it vectorises on any
    // x86-64 (floor needs SSE4.1 and otherwise becomes a libm call per element).
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO; // |r| <= ln2 / 2
    // Taylor series of e^r to degree 7 (error < 2e-8 relative on |r| <= 0.35)
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2^n from t's bits: t = 1.5 * 2^23 + n, so its bits are 0x4B40_0000 + n. Integer ops
    // only; `n as i32` would be a saturating scalar conversion that stops vectorisation.
    let scale = f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23);
    p * scale
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_libm() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert!(exp(-1e9) >= 0.0 && exp(-1e9) < 1e-37);
    }
}
