//! `optim.minutes`: how many steps fit in a wall-clock budget. The cosine decay needs the total
//! before it starts, so the run times its first steps and fixes the total at the end of the
//! warm-up; it plans again every [`REPLAN_EVERY`] steps from the pace of the last ones, since
//! these shared machines change speed by 1.5x within an hour. The decay then still ends at the
//! floor when the time is up.

use std::time::{Duration, Instant};

/// Steps after the start (or a resume) that are not timed: the first ones are slower while
/// libtorch's allocator and the loader's prefetch warm up.
pub const UNTIMED_STEPS: u64 = 5;
/// Timed steps at least, so one slow step does not set the pace.
pub const MIN_TIMED_STEPS: u64 = 25;
/// Steps between two plans after the first (a window that holds a checkpoint write at the demo's
/// `output.checkpoint_every`, so the pace includes it).
pub const REPLAN_EVERY: u64 = 250;
/// Share of the time left that is planned for steps; the rest is for what the timed steps may
/// not contain (the last checkpoint and plots) and a machine that slows down after the last
/// plan.
pub const PLANNED_SHARE: f64 = 0.97;

/// The steps a run whose budget ends at `deadline` takes.
pub struct StepBudget {
    deadline: Instant,
    /// The step count at which the next plan is made.
    plan_at: u64,
    first_timed: u64,
    /// Where the pace of the next plan is timed from (step count, time).
    window: Option<(u64, Instant)>,
}

/// A plan: the total, and the pace it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub total_steps: u64,
    pub seconds_per_step: f64,
    pub timed_steps: u64,
}

impl StepBudget {
    /// A budget for a run that is at step `start` (0, or where it resumed) and warms up for
    /// `warmup_steps`.
    pub fn new(deadline: Instant, start: u64, warmup_steps: u64) -> Self {
        let first_timed = start + UNTIMED_STEPS;
        StepBudget {
            deadline,
            plan_at: warmup_steps.max(first_timed + MIN_TIMED_STEPS),
            first_timed,
            window: None,
        }
    }

    /// Called when step count `step` has been reached at `now`; returns a plan at the end of
    /// the warm-up and every [`REPLAN_EVERY`] steps after it.
    pub fn after_step(&mut self, step: u64, now: Instant, cap: u64) -> Option<Decision> {
        if step == self.first_timed {
            self.window = Some((step, now));
        }
        if step < self.plan_at {
            return None;
        }
        let (from, since) = self.window?;
        self.window = Some((step, now));
        self.plan_at = step + REPLAN_EVERY;
        let timed_steps = step - from;
        let seconds_per_step = (now - since).as_secs_f64() / timed_steps.max(1) as f64;
        let left = self.deadline.saturating_duration_since(now);
        Some(Decision {
            total_steps: steps_that_fit(step, seconds_per_step, left, cap),
            seconds_per_step,
            timed_steps,
        })
    }
}

/// The total when `step` steps are done, each takes `seconds_per_step`, and `left` remains:
/// never fewer than are done, never more than `cap`.
pub fn steps_that_fit(step: u64, seconds_per_step: f64, left: Duration, cap: u64) -> u64 {
    let more = left.as_secs_f64() * PLANNED_SHARE / seconds_per_step.max(1e-9);
    let more = if more.is_finite() {
        more.floor() as u64
    } else {
        0
    };
    step.saturating_add(more).min(cap).max(step)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_that_fit_plan_most_of_the_time_left_within_the_cap() {
        let left = Duration::from_secs(100);
        // 100 s * 0.97 at 0.5 s per step = 194 more
        assert_eq!(steps_that_fit(100, 0.5, left, 10_000), 294);
        assert_eq!(steps_that_fit(100, 0.5, left, 250), 250, "capped");
        assert_eq!(steps_that_fit(100, 0.5, Duration::ZERO, 10_000), 100);
        assert_eq!(
            steps_that_fit(300, 0.5, left, 200),
            300,
            "never fewer than done"
        );
        assert_eq!(
            steps_that_fit(7, 0.0, left, 50),
            50,
            "a zero pace is capped"
        );
    }

    #[test]
    fn plans_come_at_the_end_of_the_warmup_and_then_from_each_window() {
        let t0 = Instant::now();
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        // deadline 1,000 s after the start; warm-up 100 steps; one step per second from step 0,
        // except the untimed first steps, which take 10 s each
        let mut b = StepBudget::new(at(1000.0), 0, 100);
        let clock = |step: u64| {
            if step <= UNTIMED_STEPS {
                10.0 * step as f64
            } else {
                10.0 * UNTIMED_STEPS as f64 + (step - UNTIMED_STEPS) as f64
            }
        };
        for step in 1..100 {
            assert_eq!(b.after_step(step, at(clock(step)), 5000), None);
        }
        let d = b
            .after_step(100, at(clock(100)), 5000)
            .expect("decided at 100");
        assert!((d.seconds_per_step - 1.0).abs() < 1e-9, "{d:?}");
        assert_eq!(d.timed_steps, 100 - UNTIMED_STEPS);
        // 145 s used, 855 left: 829 more steps
        assert_eq!(d.total_steps, 100 + (855.0 * PLANNED_SHARE) as u64);
        for step in 101..(100 + REPLAN_EVERY) {
            assert_eq!(b.after_step(step, at(clock(step)), 5000), None);
        }
        // the machine halves its speed: the next plan sees only the last window's pace
        let slower = at(clock(100) + 2.0 * REPLAN_EVERY as f64);
        let d = b
            .after_step(100 + REPLAN_EVERY, slower, 5000)
            .expect("planned again");
        assert_eq!(d.timed_steps, REPLAN_EVERY);
        assert!((d.seconds_per_step - 2.0).abs() < 1e-9, "{d:?}");
        let left = 1000.0 - (clock(100) + 2.0 * REPLAN_EVERY as f64);
        assert_eq!(
            d.total_steps,
            100 + REPLAN_EVERY + (left * PLANNED_SHARE / 2.0) as u64
        );
    }

    #[test]
    fn a_short_warmup_still_times_enough_steps_and_a_resume_times_its_own() {
        let t0 = Instant::now();
        let mut b = StepBudget::new(t0 + Duration::from_secs(60), 40, 10);
        for step in 41..(40 + UNTIMED_STEPS + MIN_TIMED_STEPS) {
            assert_eq!(b.after_step(step, t0, 1000), None, "step {step}");
        }
        let d = b
            .after_step(40 + UNTIMED_STEPS + MIN_TIMED_STEPS, t0, 1000)
            .expect("decided");
        assert_eq!(d.timed_steps, MIN_TIMED_STEPS);
    }
}
