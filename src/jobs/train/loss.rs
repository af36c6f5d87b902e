//! The binary focal loss of the critic's pair logits (`docs/MODEL.md#relative-action-critic`: gamma 2, alpha 0.5).

use candle_core::Tensor;

/// `softplus(x) = max(x, 0) + ln(1 + e^-|x|)`, stable for any x.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Binary focal loss per pair: with `s = z (2y - 1)`, `p_t = sigmoid(s)`,
/// `-alpha_t (1 - p_t)^gamma log p_t = alpha_t exp(-gamma softplus(s)) softplus(-s)`,
/// `alpha_t = alpha` for label 1 and `1 - alpha` for label 0.
pub fn focal_loss(
    logits: &Tensor,
    labels: &Tensor,
    gamma: f64,
    alpha: f64,
) -> candle_core::Result<Tensor> {
    let sign = ((labels * 2.0)? - 1.0)?;
    let s = (logits * &sign)?;
    let alpha_t = ((labels * (2.0 * alpha - 1.0))? + (1.0 - alpha))?;
    let modulating = (softplus(&s)? * -gamma)?.exp()?;
    alpha_t * modulating * softplus(&s.neg()?)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn loss(z: f32, y: f32, gamma: f64, alpha: f64) -> f32 {
        let t = |v: f32| Tensor::new(&[v], &Device::Cpu).unwrap();
        focal_loss(&t(z), &t(y), gamma, alpha)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0]
    }

    #[test]
    fn matches_hand_computed_values() {
        // -alpha_t (1 - p_t)^gamma ln p_t with p = sigmoid(z), p_t = p (y = 1) or 1 - p.
        // z = 2, y = 1, gamma 2, alpha 0.25: p_t = 0.880797, 0.25 * 0.119203^2 * 0.126928.
        let cases = [
            (2.0, 1.0, 2.0, 0.25, 4.508_907_088_100_953e-4),
            // The same logit against label 0: p_t = 0.119203, alpha_t = 0.75.
            (2.0, 0.0, 2.0, 0.25, 1.237_558_634_566_055_6),
            // gamma 0 is half the cross-entropy with alpha 0.5: 0.5 ln(1 + e^0.5).
            (-0.5, 1.0, 0.0, 0.5, 0.487_038_492_090_053_4),
            // z = 0: p_t = 0.5, 0.5 * 0.25 * ln 2.
            (0.0, 0.0, 2.0, 0.5, 0.086_643_397_569_993_16),
            (-3.0, 0.0, 1.0, 0.75, 5.760_743_934_425_343e-4),
            // A confident wrong logit: (1 - p_t)^2 ~ 1, 0.5 * softplus(10) ~ 5.
            (10.0, 0.0, 2.0, 0.5, 4.999_568_729_006_935),
        ];
        for (z, y, gamma, alpha, want) in cases {
            let got = loss(z, y, gamma, alpha) as f64;
            assert!(
                (got - want).abs() <= 1e-6 * want.max(1.0),
                "z {z} y {y} gamma {gamma} alpha {alpha}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn is_stable_for_extreme_logits() {
        assert!(loss(80.0, 1.0, 2.0, 0.5) < 1e-20);
        assert!((loss(-80.0, 1.0, 2.0, 0.5) - 40.0).abs() < 1e-3);
        assert!(loss(1e4, 0.0, 2.0, 0.5).is_finite());
    }
}
