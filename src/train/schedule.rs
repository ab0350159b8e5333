//! Learning-rate schedules. burn 0.22 has no one-cycle schedule, so this is PyTorch's
//! `torch.optim.lr_scheduler.OneCycleLR` (two phases, cosine annealing), the schedule the
//! Mesh2NeRF paper trains with (max 1e-3, pct_start 0.001, 50,000 steps; REFERENCE §3).

/// `OneCycleLR(max_lr, total_steps, pct_start, anneal_strategy='cos', div_factor, final_div_factor,
/// three_phase=False)`, as in torch/optim/lr_scheduler.py.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OneCycle {
    pub max_lr: f64,
    pub total_steps: u64,
    pub pct_start: f64,
    /// initial_lr = max_lr / div_factor (PyTorch's default 25).
    pub div_factor: f64,
    /// min_lr = initial_lr / final_div_factor (PyTorch's default 1e4).
    pub final_div_factor: f64,
}

impl OneCycle {
    /// The paper's single-scene schedule.
    pub fn mesh2nerf(total_steps: u64) -> OneCycle {
        OneCycle {
            max_lr: 1e-3,
            total_steps,
            pct_start: 0.001,
            div_factor: 25.0,
            final_div_factor: 1e4,
        }
    }

    fn cos_anneal(start: f64, end: f64, pct: f64) -> f64 {
        end + (start - end) / 2.0 * ((std::f64::consts::PI * pct).cos() + 1.0)
    }

    /// The rate at step `step` (0-based; PyTorch's value after `step` calls of `scheduler.step()`).
    pub fn lr(&self, step: u64) -> f64 {
        self.lr_at(step as f64)
    }

    /// The rate at a fractional step (a time-budgeted run's progress, in steps); equal to
    /// [`OneCycle::lr`] on whole steps.
    pub fn lr_at(&self, step: f64) -> f64 {
        let initial = self.max_lr / self.div_factor;
        let min = initial / self.final_div_factor;
        let warm_end = self.pct_start * self.total_steps as f64 - 1.0;
        let last = self.total_steps as f64 - 1.0;
        let s = step.clamp(0.0, self.total_steps.saturating_sub(1) as f64);
        // PyTorch walks the phases in order and uses the first whose end_step >= step.
        if s <= warm_end {
            Self::cos_anneal(initial, self.max_lr, if warm_end > 0.0 { s / warm_end } else { 1.0 })
        } else {
            Self::cos_anneal(self.max_lr, min, (s - warm_end) / (last - warm_end))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_cycle_matches_pytorchs_closed_form() {
        let s = OneCycle {
            max_lr: 1e-3,
            total_steps: 1000,
            pct_start: 0.3,
            div_factor: 25.0,
            final_div_factor: 1e4,
        };
        // Starts at max/25, peaks at step pct·N − 1 = 299, ends at max/25/1e4 on the last step.
        assert!((s.lr(0) - 4e-5).abs() < 1e-15);
        assert!((s.lr(299) - 1e-3).abs() < 1e-15);
        assert!((s.lr(999) - 4e-9).abs() < 1e-18);
        // Halfway through warm-up the cosine is at its midpoint.
        assert!(
            (s.lr(149) - (4e-5 + (1e-3 - 4e-5) * (1.0 - (std::f64::consts::PI * 149.0 / 299.0).cos()) / 2.0)).abs()
                < 1e-15
        );
        // Monotone up, then monotone down.
        assert!((0..299).all(|i| s.lr(i) < s.lr(i + 1)));
        assert!((299..999).all(|i| s.lr(i) > s.lr(i + 1)));
        // The paper's schedule: 50 warm-up steps of 50,000 (pct 0.001 → peak at step 49).
        // Fractional steps lie between their neighbours; past the end the rate stays at its last.
        assert!(s.lr_at(500.5) < s.lr(500) && s.lr_at(500.5) > s.lr(501));
        assert_eq!(s.lr_at(5000.0), s.lr(999));
        let p = OneCycle::mesh2nerf(50_000);
        assert!((p.lr(49) - 1e-3).abs() < 1e-15 && p.lr(48) < 1e-3 && p.lr(50) < 1e-3);
    }
}
