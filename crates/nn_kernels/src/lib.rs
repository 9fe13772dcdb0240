//! Elementwise kernels of srcloc's frozen extractor that torch's CPU build runs slower than
//! memory allows.
//!
//! ALIKED gates every convolution with SELU; torch computes it through a vectorised `expm1`
//! that is several times slower than a pass over the same memory (docs/measurements.md,
//! "Extractor"). [`selu_in_place`] is the same function to float32 rounding, in one pass, on
//! the caller's rayon pool.

use rayon::prelude::*;

/// SELU's λ = 1.0507009873554805 (Klambauer et al. 2017; torch's `nn.SELU`), rounded to f32.
pub const SELU_SCALE: f32 = 1.050_701;
/// SELU's α = 1.6732632423543772, rounded to f32.
pub const SELU_ALPHA: f32 = 1.673_263_2;

/// Values per task: large enough that rayon's hand-off is noise beside the pass, small enough
/// that a 240 × 320 × 16 map splits over the threads.
const CHUNK: usize = 1 << 15;

/// SELU in place: `λ·x` for `x > 0`, `λα·(eˣ − 1)` otherwise, NaN kept, `-∞` → `-λα`.
///
/// Within 2 float32 ulps of `λα·expm1(x)` (and exact for `x > 0` up to the product's
/// rounding), so torch's `selu` and this give features equal to float32 rounding. Runs on the
/// current rayon pool (the caller's `install` picks the thread count), each chunk compiled for
/// AVX2 + FMA where the CPU has them; every path runs the same IEEE arithmetic (no FMA
/// contraction), so the result does not depend on the CPU or the thread count.
pub fn selu_in_place(values: &mut [f32]) {
    values.par_chunks_mut(CHUNK).for_each(selu_chunk);
}

fn selu_chunk(chunk: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        fn avx2(chunk: &mut [f32]) {
            selu_portable(chunk)
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { avx2(chunk) };
        }
    }
    selu_portable(chunk)
}

#[inline(always)]
fn selu_portable(chunk: &mut [f32]) {
    for v in chunk.iter_mut() {
        *v = selu(*v);
    }
}

/// 1.5 · 2²³: adding it rounds a float below 2²² in magnitude to the nearest integer, which
/// then sits in the low mantissa bits (a branch-free, vectorisable round).
const ROUND_MAGIC: f32 = 12_582_912.0;
/// ln 2 in two parts (Cody–Waite): `LN2_HI` = 0.693359375 = 355/512, so `n · LN2_HI` is
/// exact for |n| < 2⁸.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Below this, eˣ − 1 is −1 in float32; clamping there keeps 2ⁿ a normal float.
const EXP_FLOOR: f32 = -87.0;

/// One value's SELU. `eˣ − 1` as `2ⁿ·p(r) + (2ⁿ − 1)` with `x = n ln 2 + r`, `|r| ≤ ln2/2` and
/// `p(r) = eʳ − 1` by its Taylor series to `r⁷` (truncation below `r⁸/8! ≈ 6e-9` there):
/// near 0 (`n = 0`) that is `p(r)` itself, which keeps `expm1`'s relative precision.
#[inline(always)]
fn selu(x: f32) -> f32 {
    // `<`, not `max`: a NaN must stay NaN (f32::max would return the floor).
    let xc = if x < EXP_FLOOR { EXP_FLOOR } else { x };
    let t = xc * std::f32::consts::LOG2_E + ROUND_MAGIC;
    let n = t - ROUND_MAGIC;
    let n_int = t.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as i32;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = r
        * (1.0
            + r * (1.0 / 2.0
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2ⁿ for n in [-126, 0] (x > 0 takes the other branch, whatever this gives there).
    let two_n = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    let expm1 = two_n * p + (two_n - 1.0);
    if x > 0.0 {
        SELU_SCALE * x
    } else {
        (SELU_SCALE * SELU_ALPHA) * expm1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The closed form in float64.
    fn reference(x: f32) -> f64 {
        let (scale, alpha) = (1.050_700_987_355_480_5_f64, 1.673_263_242_354_377_3_f64);
        let x = f64::from(x);
        if x > 0.0 {
            scale * x
        } else {
            scale * alpha * x.exp_m1()
        }
    }

    fn ulps_from_reference(x: f32) -> f64 {
        let want = reference(x);
        let ulp = f64::from(f32::EPSILON) * want.abs().max(f64::from(f32::MIN_POSITIVE));
        (f64::from(selu(x)) - want).abs() / ulp
    }

    #[test]
    fn special_values() {
        assert!(selu(f32::NAN).is_nan());
        assert_eq!(selu(f32::INFINITY), f32::INFINITY);
        assert!((f64::from(selu(f32::NEG_INFINITY)) - reference(-1e30)).abs() < 1e-6);
        assert_eq!(selu(0.0), 0.0);
        assert_eq!(selu(-0.0), 0.0);
        for x in [
            -1e-30_f32, -1e-12, -1e-6, -0.3465, -0.3466, -1.0, -20.0, -87.0, -88.0, -1e4,
        ] {
            assert!(
                ulps_from_reference(x) <= 2.0,
                "x = {x}: {} ulps",
                ulps_from_reference(x)
            );
        }
    }

    proptest! {
        #[test]
        fn within_two_ulps_of_the_closed_form(x in -100.0_f32..100.0) {
            prop_assert!(ulps_from_reference(x) <= 2.0, "x = {}: {} ulps", x, ulps_from_reference(x));
        }

        #[test]
        fn within_two_ulps_near_zero(x in -1e-3_f32..1e-3) {
            prop_assert!(ulps_from_reference(x) <= 2.0, "x = {}: {} ulps", x, ulps_from_reference(x));
        }
    }

    #[test]
    fn the_slice_pass_is_the_scalar_function_at_any_thread_count() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let values: Vec<f32> = (0..3 * CHUNK + 17)
            .map(|_| rng.random_range(-8.0..8.0))
            .collect();
        let want: Vec<f32> = values.iter().map(|&x| selu(x)).collect();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut got = values.clone();
            pool.install(|| selu_in_place(&mut got));
            assert_eq!(got, want, "{threads} threads");
        }
    }
}
