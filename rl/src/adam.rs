//! Adam (as `torch.optim.Adam`, no weight decay) with its state in the open, so that
//! a checkpoint holds the moments and the step count and `--resume` continues exactly;
//! and global gradient-norm clipping (as `clip_grad_norm_`).

use tch::{Kind, Tensor};

/// First and second moments per variable, and the step count.
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
    /// `(name, m, v)` in the order of the variables given to [`Adam::new`].
    pub moments: Vec<(String, Tensor, Tensor)>,
}

impl Adam {
    /// Zero moments for `vars` (name, tensor).
    pub fn new(vars: &[(String, Tensor)], eps: f64) -> Adam {
        let moments = vars
            .iter()
            .map(|(n, t)| (n.clone(), t.zeros_like().detach(), t.zeros_like().detach()))
            .collect();
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
            moments,
        }
    }

    /// One step at learning rate `lr` over `vars` (same order as at `new`); variables
    /// without a gradient are left alone.
    pub fn step(&mut self, vars: &[(String, Tensor)], lr: f64) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for ((_, var), (_, m, v)) in vars.iter().zip(self.moments.iter_mut()) {
                let g = var.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(self.beta1);
                let _ = m.g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = (&*v / bc2).sqrt() + self.eps;
                let update = (&*m / bc1) / denom * lr;
                let mut p = var.shallow_clone();
                let _ = p.g_sub_(&update);
            }
        });
    }
}

/// Zeroes the gradients of `vars`.
pub fn zero_grad(vars: &[(String, Tensor)]) {
    for (_, v) in vars {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.detach_().zero_();
        }
    }
}

/// The global L2 norm of the gradients; scales them down to `max_norm` when above it
/// (`max_norm` 0: no clipping). Returns the norm before clipping.
pub fn clip_grad_norm(vars: &[(String, Tensor)], max_norm: f64) -> f64 {
    let grads: Vec<Tensor> = vars
        .iter()
        .map(|(_, v)| v.grad())
        .filter(|g| g.defined())
        .collect();
    if grads.is_empty() {
        return 0.0;
    }
    let total = tch::no_grad(|| {
        let sq: Vec<Tensor> = grads
            .iter()
            .map(|g| g.pow_tensor_scalar(2).sum(Kind::Float))
            .collect();
        Tensor::stack(&sq, 0)
            .sum(Kind::Float)
            .sqrt()
            .double_value(&[])
    });
    if max_norm > 0.0 && total > max_norm {
        let scale = max_norm / (total + 1e-6);
        tch::no_grad(|| {
            for g in &grads {
                let mut g = g.shallow_clone();
                let _ = g.g_mul_scalar_(scale);
            }
        });
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two steps on f(x) = Σ x², against values worked out by hand from the update
    /// rule: m̂ = g, v̂ = g² at step 1, so every coordinate moves by lr·g/(|g| + eps).
    #[test]
    fn first_steps_match_the_update_rule() {
        let x = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let vars = vec![("x".to_string(), x.shallow_clone())];
        let mut adam = Adam::new(&vars, 1e-8);
        zero_grad(&vars);
        (&x * &x).sum(Kind::Float).backward();
        adam.step(&vars, 0.1);
        let got: Vec<f32> = Vec::try_from(x.detach()).unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-6 && (got[1] + 1.9).abs() < 1e-6,
            "{got:?}"
        );
        // Step 2: g = 2x = (1.8, -3.8); m = 0.9·m1 + 0.1·g, v likewise, bias-corrected.
        zero_grad(&vars);
        (&x * &x).sum(Kind::Float).backward();
        adam.step(&vars, 0.1);
        let got2: Vec<f32> = Vec::try_from(x.detach()).unwrap();
        for (i, (g1, g2)) in [(2.0f64, 1.8f64), (-4.0, -3.8)].into_iter().enumerate() {
            let m = (0.9 * 0.1 * g1 + 0.1 * g2) / (1.0 - 0.81);
            let v = (0.999 * 0.001 * g1 * g1 + 0.001 * g2 * g2) / (1.0 - 0.999f64.powi(2));
            let want = got[i] as f64 - 0.1 * m / (v.sqrt() + 1e-8);
            assert!(
                (got2[i] as f64 - want).abs() < 1e-5,
                "{i}: {} vs {want}",
                got2[i]
            );
        }
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let x = Tensor::from_slice(&[3.0f32, 4.0]).set_requires_grad(true);
        let vars = vec![("x".to_string(), x.shallow_clone())];
        (&x * 1.0).sum(Kind::Float).backward(); // g = (1, 1), |g| = √2
        let before = clip_grad_norm(&vars, 0.5);
        assert!((before - 2f64.sqrt()).abs() < 1e-6);
        let g: Vec<f32> = Vec::try_from(x.grad()).unwrap();
        let norm = ((g[0] * g[0] + g[1] * g[1]) as f64).sqrt();
        assert!((norm - 0.5).abs() < 1e-5, "{norm}");
    }
}
