//! How close a policy's executed actions are to what the scripted expert would do in the same
//! world state. The expert is a function of the state, so it can label every state a policy
//! reaches (as DAgger does). Per step this is far less noisy than a success count: it tells a
//! policy that heads the wrong way from one that gets there and fumbles the grasp.

use crate::grasps::median;
use crate::world::Action;
use serde::{Deserialize, Serialize};

/// Horizontal command (in action units, 1 = a full step) below which the direction of a move
/// is not compared: the expert holding still, or a policy barely moving.
const MIN_XY: f32 = 0.2;

/// One episode's step-by-step comparison with the expert.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct AgreementLog {
    /// Angle (degrees) between the policy's and the expert's horizontal command, on the steps
    /// where both move horizontally.
    pub xy_angle_deg: Vec<f32>,
    /// Steps compared, and those where the gripper command had the expert's sign
    /// (close > 0, open otherwise).
    pub steps: u32,
    pub gripper_agree: u32,
}

impl AgreementLog {
    /// Compare the executed `policy` action with the `expert`'s for the state before that step.
    pub fn record(&mut self, policy: &Action, expert: &Action) {
        self.steps += 1;
        if (policy[6] > 0.0) == (expert[6] > 0.0) {
            self.gripper_agree += 1;
        }
        let (p, e) = ([policy[0], policy[1]], [expert[0], expert[1]]);
        let (np, ne) = (p[0].hypot(p[1]), e[0].hypot(e[1]));
        if np >= MIN_XY && ne >= MIN_XY {
            let cos = ((p[0] * e[0] + p[1] * e[1]) / (np * ne)).clamp(-1.0, 1.0);
            self.xy_angle_deg.push(cos.acos().to_degrees());
        }
    }
}

/// A suite's agreement, pooled over its episodes' steps.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct AgreementSummary {
    /// Median angle between the horizontal commands (None when no step had both moving).
    pub median_xy_angle_deg: Option<f32>,
    /// Fraction of compared moves within 30° of the expert's direction.
    pub xy_within_30deg: f32,
    /// Fraction of steps whose gripper command had the expert's sign.
    pub gripper_agreement: f32,
}

impl AgreementSummary {
    pub fn of<'a>(logs: impl IntoIterator<Item = &'a AgreementLog>) -> Self {
        let (mut angles, mut steps, mut agree) = (Vec::new(), 0u32, 0u32);
        for log in logs {
            angles.extend_from_slice(&log.xy_angle_deg);
            steps += log.steps;
            agree += log.gripper_agree;
        }
        let within = angles.iter().filter(|a| **a <= 30.0).count() as f32;
        Self {
            xy_within_30deg: within / angles.len().max(1) as f32,
            median_xy_angle_deg: median(angles),
            gripper_agreement: agree as f32 / steps.max(1) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn act(x: f32, y: f32, grip: f32) -> Action {
        [x, y, 0.0, 0.0, 0.0, 0.0, grip]
    }

    #[test]
    fn angles_only_where_both_move_and_gripper_by_sign() {
        let mut log = AgreementLog::default();
        log.record(&act(1.0, 0.0, 1.0), &act(0.0, 1.0, 1.0)); // 90°, gripper agrees
        log.record(&act(0.05, 0.0, -1.0), &act(1.0, 0.0, 1.0)); // policy still, gripper differs
        log.record(&act(-1.0, -1.0, 0.0), &act(-1.0, -1.0, -1.0)); // 0°, "keep" counts as open
        assert_eq!(log.steps, 3);
        assert_eq!(log.gripper_agree, 2);
        assert_eq!(log.xy_angle_deg.len(), 2);
        assert!((log.xy_angle_deg[0] - 90.0).abs() < 1e-4);
        assert!(log.xy_angle_deg[1].abs() < 1e-2);
        let s = AgreementSummary::of([&log]);
        assert!((s.gripper_agreement - 2.0 / 3.0).abs() < 1e-6);
        assert_eq!(s.xy_within_30deg, 0.5);
        assert!((s.median_xy_angle_deg.unwrap() - 45.0).abs() < 1e-2);
    }
}
