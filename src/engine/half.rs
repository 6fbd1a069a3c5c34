//! IEEE 754 half precision, for tensors stored at 16 bits.

/// `v` as IEEE 754 half-precision bits, rounded to nearest even (overflow to ±∞).
pub fn bits(v: f32) -> u16 {
    let x = v.to_bits();
    let sign = ((x >> 16) & 0x8000) as u16;
    let exp = ((x >> 23) & 0xff) as i32;
    let man = x & 0x7f_ffff;
    if exp == 0xff {
        return sign | 0x7c00 | if man != 0 { 0x200 } else { 0 };
    }
    let e = exp - 127 + 15;
    if e >= 0x1f {
        return sign | 0x7c00;
    }
    if e <= 0 {
        if e < -10 {
            return sign;
        }
        // Subnormal: the implicit bit joins the mantissa, shifted into place.
        let m = man | 0x80_0000;
        let shift = (14 - e) as u32;
        let half = 1u32 << (shift - 1);
        let rest = m & ((1 << shift) - 1);
        let mut h = m >> shift;
        if rest > half || (rest == half && h & 1 == 1) {
            h += 1;
        }
        return sign | h as u16;
    }
    let mut h = ((e as u32) << 10) | (man >> 13);
    let rest = man & 0x1fff;
    if rest > 0x1000 || (rest == 0x1000 && h & 1 == 1) {
        h += 1;
    }
    sign | h as u16
}

/// Half-precision bits as `f32` (exact: every half value is an `f32`).
#[inline]
pub fn value(h: u16) -> f32 {
    let sign = ((h & 0x8000) as u32) << 16;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    match exp {
        // Subnormal (or zero): man · 2⁻²⁴, exact in f32.
        0 => f32::from_bits(sign | (man as f32 * f32::from_bits(0x3380_0000)).to_bits()),
        0x1f => f32::from_bits(sign | 0x7f80_0000 | (man << 13)),
        _ => f32::from_bits(sign | ((exp + 127 - 15) << 23) | (man << 13)),
    }
}

/// Whether half-precision bits hold a finite value (not an infinity or NaN: those have
/// every exponent bit set).
#[inline]
pub fn is_finite(h: u16) -> bool {
    h & 0x7c00 != 0x7c00
}

/// `v` rounded to the nearest half-precision value.
pub fn round(v: f32) -> f32 {
    value(bits(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bit test for finite values agrees with the values.
    #[test]
    fn finite_bits_are_finite_values() {
        for h in 0..=u16::MAX {
            assert_eq!(is_finite(h), value(h).is_finite(), "{h:#06x}");
        }
    }

    /// Every half value converts to the `f32` its definition gives.
    #[test]
    fn every_value_is_exact() {
        for h in 0..=u16::MAX {
            let sign = if h & 0x8000 != 0 { -1.0f64 } else { 1.0 };
            let exp = ((h >> 10) & 0x1f) as i32;
            let man = (h & 0x3ff) as f64;
            let want = match exp {
                0 => sign * man * 2f64.powi(-24),
                0x1f if man == 0.0 => sign * f64::INFINITY,
                0x1f => f64::NAN,
                _ => sign * (1.0 + man / 1024.0) * 2f64.powi(exp - 15),
            };
            let got = value(h);
            if want.is_nan() {
                assert!(got.is_nan(), "{h:#06x}");
            } else {
                assert_eq!(got.to_bits(), (want as f32).to_bits(), "{h:#06x}");
            }
        }
    }

    #[test]
    fn round_trip() {
        for v in [
            0.0f32, -0.0, 1.0, -2.5, 65504.0, 6.1e-5, 3.0e-7, 0.1, -0.0123,
        ] {
            let r = round(v);
            assert!((r - v).abs() <= v.abs() * 4.9e-4 + 6e-8, "{v} → {r}");
            assert_eq!(round(r), r, "rounding is idempotent at {v}");
        }
        assert_eq!(bits(1.0), 0x3c00);
        assert_eq!(bits(-2.0), 0xc000);
        assert_eq!(bits(65504.0), 0x7bff);
        assert_eq!(value(0x7bff), 65504.0);
        assert_eq!(value(bits(1e6)), f32::INFINITY);
        assert!(value(bits(f32::NAN)).is_nan());
        // Ties go to even: 1 + 2⁻¹¹ lies halfway between 1 and 1 + 2⁻¹⁰.
        assert_eq!(round(1.0 + 2f32.powi(-11)), 1.0);
        assert_eq!(
            round(1.0 + 3.0 * 2f32.powi(-11)),
            1.0 + 2.0 * 2f32.powi(-10)
        );
    }
}
