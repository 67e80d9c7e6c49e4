//! `SimCC` decoding (`RTMPose`): per joint one 1-D classification over
//! `W·r` x bins and one over `H·r` y bins. The joint is at the arg-max of
//! each (refined by a parabola through the peak and its neighbours), in
//! input pixels `bin / r`; its confidence is the smaller of the two maxima.

use crate::crop::Crop;
use crate::spec::Output;
use crate::PoseError;

/// Sub-bin arg-max of a 1-D vector: the vertex of the parabola through the
/// peak and its two neighbours; and the peak value.
#[must_use]
pub fn argmax_1d(v: &[f32]) -> (f64, f64) {
    let (mut bi, mut best) = (0usize, f32::NEG_INFINITY);
    for (i, &x) in v.iter().enumerate() {
        if x > best {
            (bi, best) = (i, x);
        }
    }
    let mut at = bi as f64;
    if bi >= 1 && bi + 1 < v.len() {
        let (a, b, c) = (f64::from(v[bi - 1]), f64::from(v[bi]), f64::from(v[bi + 1]));
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            at += (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    (at, f64::from(best))
}

/// Decode `simcc_x` (`1×K×(W·r)`) and `simcc_y` (`1×K×(H·r)`) into image
/// pixels through `crop`. `flipped` are the outputs of the mirrored input,
/// already swapped left/right by the caller when flip testing.
pub fn decode(
    model: &str,
    x: &Output,
    y: &Output,
    crop: &Crop,
    split_ratio: f64,
) -> Result<Vec<[f64; 3]>, PoseError> {
    let dims = |o: &Output| match o.shape.as_slice() {
        [1, k, n] | [k, n] => Some((*k, *n)),
        _ => None,
    };
    let (kx, nx) = dims(x).ok_or_else(|| x.bad_shape(model, "1×K×(W·r)"))?;
    let (ky, ny) = dims(y).ok_or_else(|| y.bad_shape(model, "1×K×(H·r)"))?;
    if kx != ky || nx == 0 || ny == 0 {
        return Err(y.bad_shape(model, &format!("1×{kx}×(H·r), as many joints as simcc_x")));
    }
    Ok((0..kx)
        .map(|k| {
            let (bx, vx) = argmax_1d(&x.data[k * nx..(k + 1) * nx]);
            let (by, vy) = argmax_1d(&y.data[k * ny..(k + 1) * ny]);
            let [ix, iy] = crop.image_from_input(bx / split_ratio, by / split_ratio);
            [ix, iy, vx.min(vy)]
        })
        .collect())
}

/// Average the vectors of the mirrored input into `x`/`y`: x bins reversed
/// (bin `n − 1 − i` ↔ `i` when `n = W·r` bins cover the mirrored input),
/// joints swapped by `pairs`.
pub fn average_flipped(
    x: &mut Output,
    y: &mut Output,
    fx: &Output,
    fy: &Output,
    pairs: &[(usize, usize)],
) {
    let k = x.shape[x.shape.len() - 2];
    let (nx, ny) = (x.shape[x.shape.len() - 1], y.shape[y.shape.len() - 1]);
    let mut partner: Vec<usize> = (0..k).collect();
    for &(a, b) in pairs {
        if a < k && b < k {
            partner[a] = b;
            partner[b] = a;
        }
    }
    for (j, &p) in partner.iter().enumerate() {
        for i in 0..nx {
            x.data[j * nx + i] = 0.5 * (x.data[j * nx + i] + fx.data[p * nx + nx - 1 - i]);
        }
        for i in 0..ny {
            y.data[j * ny + i] = 0.5 * (y.data[j * ny + i] + fy.data[p * ny + i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gauss(n: usize, at: f64, sigma: f64) -> Vec<f32> {
        (0..n)
            .map(|i| (-(i as f64 - at).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
            .collect()
    }

    #[test]
    fn decodes_joints_through_the_crop() {
        // Input 192 × 256, r = 2: x bins 384, y bins 512.
        let crop = Crop::from_box([40.0, 30.0, 150.0, 200.0], [192, 256], 1.0);
        let truth = [(70.3, 101.8), (150.0, 60.25)];
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for &(tx, ty) in &truth {
            let [u, v] = crop.input_from_image(tx, ty);
            xs.extend(gauss(384, u * 2.0, 3.0));
            ys.extend(gauss(512, v * 2.0, 3.0));
        }
        let x = Output {
            name: "simcc_x".into(),
            shape: vec![1, 2, 384],
            data: xs,
        };
        let y = Output {
            name: "simcc_y".into(),
            shape: vec![1, 2, 512],
            data: ys,
        };
        let k = decode("m", &x, &y, &crop, 2.0).expect("decoded");
        for (p, t) in k.iter().zip(&truth) {
            // A parabola on a Gaussian of σ = 3 bins is good to ~0.05 bin.
            assert!(
                (p[0] - t.0).abs() < 0.1 && (p[1] - t.1).abs() < 0.1,
                "{p:?} {t:?}"
            );
            assert!((p[2] - 1.0).abs() < 0.01);
        }
        let bad = Output {
            shape: vec![1, 3, 512],
            data: vec![0.0; 3 * 512],
            ..y.clone()
        };
        assert!(matches!(
            decode("m", &x, &bad, &crop, 2.0),
            Err(PoseError::BadOutput { .. })
        ));
    }

    #[test]
    fn flip_averaging_mirrors_x_and_swaps_pairs() {
        let mk = |data: Vec<f32>, n| Output {
            name: "o".into(),
            shape: vec![1, 2, n],
            data,
        };
        // Joint 0 at x bin 2 of 8; mirrored input shows it as joint 1 at bin 5.
        let mut x = mk([gauss(8, 2.0, 1.0), gauss(8, 6.0, 1.0)].concat(), 8);
        let fx = mk([gauss(8, 1.0, 1.0), gauss(8, 5.0, 1.0)].concat(), 8);
        let mut y = mk(vec![0.0; 8], 4);
        let fy = mk(vec![1.0; 8], 4);
        average_flipped(&mut x, &mut y, &fx, &fy, &[(0, 1)]);
        let (b0, v0) = argmax_1d(&x.data[..8]);
        assert!(
            (b0 - 2.0).abs() < 1e-9 && (v0 - 1.0).abs() < 1e-6,
            "{b0} {v0}"
        );
        let (b1, _) = argmax_1d(&x.data[8..]);
        assert!((b1 - 6.0).abs() < 1e-9);
        assert!((y.data[0] - 0.5).abs() < 1e-6);
    }
}
