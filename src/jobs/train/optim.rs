//! The optimizer: AdamW with decoupled weight decay and bias correction (the update of
//! candle-nn's, written out because candle-nn keeps its moments private and a resumed run
//! needs them), the warm-up + cosine learning-rate schedule, and global-norm clipping.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context as _;
use candle_core::{Device, Tensor, Var};

/// AdamW's hyper-parameters (the learning rate comes per step from the schedule).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled: `theta <- theta (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps)`.
    pub weight_decay: f64,
}

/// AdamW's state: first and second moments per variable and the step count.
pub struct AdamW {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}

impl AdamW {
    /// Zero moments for `vars`.
    pub fn new(vars: &[Var]) -> anyhow::Result<AdamW> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(AdamW {
            m: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            v: vars.iter().map(zeros).collect::<candle_core::Result<_>>()?,
            t: 0,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// One update of every variable with a gradient (`grads[k]` for `vars[k]`; a variable
    /// without one keeps its value and moments).
    pub fn step(
        &mut self,
        vars: &[Var],
        grads: &[Option<Tensor>],
        lr: f64,
        c: &AdamWConfig,
    ) -> anyhow::Result<()> {
        anyhow::ensure!(
            vars.len() == grads.len() && vars.len() == self.m.len(),
            "AdamW: {} variables, {} gradients, {} moments",
            vars.len(),
            grads.len(),
            self.m.len()
        );
        self.t += 1;
        let (b1, b2) = (c.beta1, c.beta2);
        let scale_m = 1.0 / (1.0 - b1.powi(self.t as i32));
        let scale_v = 1.0 / (1.0 - b2.powi(self.t as i32));
        for (k, var) in vars.iter().enumerate() {
            let Some(g) = &grads[k] else { continue };
            let m = ((&self.m[k] * b1)? + (g * (1.0 - b1))?)?;
            let v = ((&self.v[k] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let step = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + c.eps)?)?;
            let theta = ((var.as_tensor() * (1.0 - lr * c.weight_decay))? - (step * lr)?)?;
            var.set(&theta)?;
            self.m[k] = m;
            self.v[k] = v;
        }
        Ok(())
    }

    /// Writes the moments (`m.NAME`, `v.NAME`) and the step (`t`).
    pub fn save(&self, names: &[String], path: &Path) -> anyhow::Result<()> {
        let mut map = HashMap::new();
        for (k, n) in names.iter().enumerate() {
            map.insert(format!("m.{n}"), self.m[k].clone());
            map.insert(format!("v.{n}"), self.v[k].clone());
        }
        map.insert("t".into(), Tensor::new(&[self.t as i64], &Device::Cpu)?);
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Reads what [`AdamW::save`] wrote, for the variables `names`.
    pub fn load(names: &[String], path: &Path) -> anyhow::Result<AdamW> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let get = |k: String| {
            t.get(&k)
                .cloned()
                .with_context(|| format!("{}: no `{k}`", path.display()))
        };
        Ok(AdamW {
            m: names
                .iter()
                .map(|n| get(format!("m.{n}")))
                .collect::<anyhow::Result<_>>()?,
            v: names
                .iter()
                .map(|n| get(format!("v.{n}")))
                .collect::<anyhow::Result<_>>()?,
            t: get("t".into())?.to_vec1::<i64>()?[0] as usize,
        })
    }
}

/// The learning-rate schedule: linear warm-up to `lr` over `warmup` steps, then cosine
/// decay to `min_lr` at `steps`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schedule {
    pub lr: f64,
    pub min_lr: f64,
    pub warmup: usize,
    pub steps: usize,
}

impl Schedule {
    /// The rate of step `step` (0-based).
    pub fn at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.steps.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((step - self.warmup) as f64 / span).min(1.0);
        self.min_lr
            + 0.5 * (self.lr - self.min_lr) * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

/// The global L2 norm of `grads`; when it exceeds `max` (> 0), every gradient is scaled by
/// `max / (norm + 1e-6)`. Returns the norm before clipping.
pub fn clip_global_norm(grads: &mut [Option<Tensor>], max: f64) -> candle_core::Result<f64> {
    let norm = grads
        .iter()
        .flatten()
        .map(|t| Ok(t.sqr()?.sum_all()?.to_scalar::<f32>()? as f64))
        .sum::<candle_core::Result<f64>>()?
        .sqrt();
    if max > 0.0 && norm > max {
        let scale = max / (norm + 1e-6);
        for t in grads.iter_mut().flatten() {
            *t = (&*t * scale)?;
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn var(v: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(v, &Device::Cpu).unwrap()).unwrap()
    }

    fn values(v: &Var) -> Vec<f32> {
        v.as_tensor().to_vec1::<f32>().unwrap()
    }

    fn grad(v: &[f32]) -> Option<Tensor> {
        Some(Tensor::new(v, &Device::Cpu).unwrap())
    }

    const C: AdamWConfig = AdamWConfig {
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: 0.01,
    };

    #[test]
    fn adamw_two_steps_match_the_hand_computed_update() {
        // theta = [1, -2]; step 1: g = [0.5, 0], step 2: g = [-0.25, 1]; lr 0.1, wd 0.01.
        // Parameter 0, step 1: m = 0.05, v = 2.5e-4, m_hat = 0.5, v_hat = 0.25,
        //   theta = 1 (1 - 0.001) - 0.1 * 0.5 / (0.5 + 1e-8) = 0.899000002.
        // Step 2: m = 0.02, v = 3.1225e-4, m_hat = 0.02 / 0.19, v_hat = 3.1225e-4 / 0.001999,
        //   theta = 0.899000002 * 0.999 - 0.1 * m_hat / (sqrt(v_hat) + 1e-8) = 0.8714672987.
        // Parameter 1 has no gradient at step 1: only the decay, -2 * 0.999 = -1.998; then
        //   m = 0.1, v = 0.001, m_hat = 0.1 / 0.19, v_hat = 0.001 / 0.001999: -2.0704156813.
        let vars = vec![var(&[1.0, -2.0])];
        let mut opt = AdamW::new(&vars).unwrap();
        opt.step(&vars, &[grad(&[0.5, 0.0])], 0.1, &C).unwrap();
        let v1 = values(&vars[0]);
        assert!((f64::from(v1[0]) - 0.899_000_002).abs() < 1e-6, "{v1:?}");
        assert!((v1[1] + 1.998).abs() < 1e-6, "{v1:?}");
        opt.step(&vars, &[grad(&[-0.25, 1.0])], 0.1, &C).unwrap();
        let v2 = values(&vars[0]);
        assert!((f64::from(v2[0]) - 0.871_467_298_7).abs() < 1e-6, "{v2:?}");
        assert!((f64::from(v2[1]) + 2.070_415_681_3).abs() < 1e-6, "{v2:?}");
        assert_eq!(opt.steps(), 2);
        let m: Vec<f32> = opt.m[0].to_vec1().unwrap();
        let v: Vec<f32> = opt.v[0].to_vec1().unwrap();
        assert!(
            (m[0] - 0.02).abs() < 1e-7 && (m[1] - 0.1).abs() < 1e-7,
            "{m:?}"
        );
        assert!(
            (v[0] - 3.1225e-4).abs() < 1e-9 && (v[1] - 1e-3).abs() < 1e-9,
            "{v:?}"
        );
    }

    #[test]
    fn a_variable_without_a_gradient_is_left_alone_and_moments_round_trip() {
        let vars = vec![var(&[1.0]), var(&[3.0])];
        let mut opt = AdamW::new(&vars).unwrap();
        opt.step(&vars, &[grad(&[1.0]), None], 0.01, &C).unwrap();
        assert_eq!(values(&vars[1]), vec![3.0]);
        let dir = tempfile::tempdir().unwrap();
        let names = vec!["a".to_string(), "b".to_string()];
        let path = dir.path().join("opt.safetensors");
        opt.save(&names, &path).unwrap();
        let mut back = AdamW::load(&names, &path).unwrap();
        assert_eq!(back.steps(), 1);
        // The same next step from the saved state as from the live one.
        let twin = vec![var(&values(&vars[0])), var(&[3.0])];
        opt.step(&vars, &[grad(&[0.5]), None], 0.01, &C).unwrap();
        back.step(&twin, &[grad(&[0.5]), None], 0.01, &C).unwrap();
        assert_eq!(values(&vars[0]), values(&twin[0]));
    }

    #[test]
    fn warmup_then_cosine() {
        let s = Schedule {
            lr: 1e-3,
            min_lr: 1e-5,
            warmup: 10,
            steps: 110,
        };
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(s.at(0), 1e-4));
        assert!(close(s.at(4), 5e-4));
        assert!(close(s.at(9), 1e-3), "the peak at the last warm-up step");
        assert!(close(s.at(10), 1e-3), "cosine starts at the peak");
        assert!(
            close(s.at(60), 5.05e-4),
            "half way: the mean of lr and min_lr"
        );
        assert!(close(s.at(109), 1.024_425_261_896_285_8e-5));
        assert!(close(s.at(110), 1e-5) && close(s.at(500), 1e-5));
        // No warm-up: the peak at step 0.
        let s = Schedule { warmup: 0, ..s };
        assert!(close(s.at(0), 1e-3));
    }

    #[test]
    fn global_norm_clipping_scales_all_gradients_together() {
        // Norm of [3, 0] and [4] is 5.
        let mut g = vec![grad(&[3.0, 0.0]), None, grad(&[4.0])];
        let norm = clip_global_norm(&mut g, 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let a: Vec<f32> = g[0].as_ref().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = g[2].as_ref().unwrap().to_vec1().unwrap();
        assert!((a[0] - 0.6).abs() < 1e-6 && a[1] == 0.0 && (b[0] - 0.8).abs() < 1e-6);
        // Under the limit, or with clipping off: unchanged.
        let mut g = vec![grad(&[0.3, 0.4])];
        assert!((clip_global_norm(&mut g, 1.0).unwrap() - 0.5).abs() < 1e-6);
        assert_eq!(
            g[0].as_ref().unwrap().to_vec1::<f32>().unwrap(),
            vec![0.3, 0.4]
        );
        let mut g = vec![grad(&[30.0, 40.0])];
        clip_global_norm(&mut g, 0.0).unwrap();
        assert_eq!(
            g[0].as_ref().unwrap().to_vec1::<f32>().unwrap(),
            vec![30.0, 40.0]
        );
    }
}
