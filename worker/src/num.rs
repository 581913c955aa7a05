//! `v.floor() as i32` without the call: x86-64's baseline instruction set has no rounding
//! instruction (SSE4.1 brings it), so `f32::floor` is a call into libm, and the grids of the
//! pipeline (clusters, ground cells, voxels, the ICP's neighbour grid) floor every point of
//! every sweep.

/// `v.floor() as i32`, exactly, NaN (0) and saturation included.
#[inline]
pub(crate) fn floor_i32(v: f32) -> i32 {
    let t = v as i32;
    // `as` truncates toward zero (and saturates); below zero a fraction rounds one lower.
    t.saturating_sub(((t as f32) > v) as i32)
}

/// `v.floor() as i64`, exactly.
#[inline]
pub(crate) fn floor_i64(v: f32) -> i64 {
    let t = v as i64;
    t.saturating_sub(((t as f32) > v) as i64)
}

/// `v.floor() as i32` of an `f64`, exactly.
#[inline]
pub(crate) fn floor_f64_i32(v: f64) -> i32 {
    let t = v as i32;
    t.saturating_sub(((t as f64) > v) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floors_exactly_as_the_library_floor_does() {
        let mut edges: Vec<f32> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            -1.0000001,
            0.99999994,
            -0.99999994,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-45,
            -1e-45,
            8388607.5,
            -8388607.5,
            16777217.0,
            2147483520.0,
            2147483648.0,
            -2147483648.0,
            -2147483904.0,
            9.3e18,
            -9.3e18,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        let mut s = 0x2545_F491_4F6C_DD1Du64;
        for _ in 0..200_000 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            // Every bit pattern's share: all exponents and signs.
            edges.push(f32::from_bits((s >> 32) as u32));
            edges.push(((s >> 40) as f32 / 65536.0 - 128.0) * 0.37);
        }
        for v in edges {
            assert_eq!(floor_i32(v), v.floor() as i32, "{v:e}");
            assert_eq!(floor_i64(v), v.floor() as i64, "{v:e}");
            let d = v as f64 * 1.000000001;
            assert_eq!(floor_f64_i32(d), d.floor() as i32, "{d:e}");
        }
    }
}
