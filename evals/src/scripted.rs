//! Scripted demonstrations, as the original ACT makes them (scripted_policy.py): end-effector
//! waypoints for each arm, planned once from the first observation (mocap poses, object poses),
//! linearly interpolated in position, quaternion and gripper, executed open loop through the mocap
//! bodies. The timings are REFERENCE.md's.
//!
//! The waypoints are the mocap points (near the fingertips). The shipped welds are too soft under
//! MuJoCo 3 to follow them, so the simulator's end-effector env uses MuJoCo's default weld
//! impedance (evals/sim/server.py); the recorded replay runs in the stock joint env.

use crate::sim::{Obs, Task};

/// A quaternion `[w, x, y, z]`.
pub type Quat = [f64; 4];

/// Rotation of `degrees` about `axis` (a unit vector), as pyquaternion's `Quaternion(axis, degrees)`.
pub fn axis_angle(axis: [f64; 3], degrees: f64) -> Quat {
    let half = degrees.to_radians() / 2.0;
    let s = half.sin();
    [half.cos(), axis[0] * s, axis[1] * s, axis[2] * s]
}

/// The Hamilton product `a * b`.
pub fn mul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    pub t: usize,
    pub xyz: [f64; 3],
    pub quat: Quat,
    /// Normalized: 0 closed, 1 open.
    pub gripper: f64,
}

fn wp(t: usize, xyz: [f64; 3], quat: Quat, gripper: f64) -> Waypoint {
    Waypoint {
        t,
        xyz,
        quat,
        gripper,
    }
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn pose(v: &[f64]) -> ([f64; 3], Quat) {
    ([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
}

/// Both arms' waypoints for an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub left: Vec<Waypoint>,
    pub right: Vec<Waypoint>,
}

/// Episode length of the scripted tasks (original ACT: 400 steps for both).
pub const EPISODE_LEN: usize = 400;

impl Plan {
    /// Plans from the first end-effector observation.
    pub fn new(task: Task, first: &Obs) -> Option<Self> {
        let (left0, lq0) = pose(first.mocap_left.as_deref()?);
        let (right0, rq0) = pose(first.mocap_right.as_deref()?);
        let env = &first.env_state;
        Some(match task {
            Task::TransferCube => {
                let cube = [*env.first()?, *env.get(1)?, *env.get(2)?];
                let pick = mul(rq0, axis_angle([0.0, 1.0, 0.0], -60.0));
                let meet_left = axis_angle([1.0, 0.0, 0.0], 90.0);
                let meet = [0.0, 0.5, 0.25];
                let id = [1.0, 0.0, 0.0, 0.0];
                Plan {
                    left: vec![
                        wp(0, left0, lq0, 0.0),
                        wp(100, add(meet, [-0.1, 0.0, -0.02]), meet_left, 1.0),
                        wp(260, add(meet, [0.02, 0.0, -0.02]), meet_left, 1.0),
                        wp(310, add(meet, [0.02, 0.0, -0.02]), meet_left, 0.0),
                        wp(360, add(meet, [-0.1, 0.0, -0.02]), id, 0.0),
                        wp(400, add(meet, [-0.1, 0.0, -0.02]), id, 0.0),
                    ],
                    right: vec![
                        wp(0, right0, rq0, 0.0),
                        wp(90, add(cube, [0.0, 0.0, 0.08]), pick, 1.0),
                        wp(130, add(cube, [0.0, 0.0, -0.015]), pick, 1.0),
                        wp(170, add(cube, [0.0, 0.0, -0.015]), pick, 0.0),
                        wp(200, add(meet, [0.05, 0.0, 0.0]), pick, 0.0),
                        wp(220, meet, pick, 0.0),
                        wp(310, meet, pick, 1.0),
                        wp(360, add(meet, [0.1, 0.0, 0.0]), pick, 1.0),
                        wp(400, add(meet, [0.1, 0.0, 0.0]), pick, 1.0),
                    ],
                }
            }
            Task::Insertion => {
                let peg = [*env.first()?, *env.get(1)?, *env.get(2)?];
                let socket = [*env.get(7)?, *env.get(8)?, *env.get(9)?];
                // As the original, both picks start from the right arm's initial orientation.
                let pick_right = mul(rq0, axis_angle([0.0, 1.0, 0.0], -60.0));
                let pick_left = mul(rq0, axis_angle([0.0, 1.0, 0.0], 60.0));
                let meet = [0.0, 0.5, 0.15];
                let lift_right = 0.00715;
                Plan {
                    left: vec![
                        wp(0, left0, lq0, 0.0),
                        wp(120, add(socket, [0.0, 0.0, 0.08]), pick_left, 1.0),
                        wp(170, add(socket, [0.0, 0.0, -0.03]), pick_left, 1.0),
                        wp(220, add(socket, [0.0, 0.0, -0.03]), pick_left, 0.0),
                        wp(285, add(meet, [-0.1, 0.0, 0.0]), pick_left, 0.0),
                        wp(340, add(meet, [-0.05, 0.0, 0.0]), pick_left, 0.0),
                        wp(400, add(meet, [-0.05, 0.0, 0.0]), pick_left, 0.0),
                    ],
                    right: vec![
                        wp(0, right0, rq0, 0.0),
                        wp(120, add(peg, [0.0, 0.0, 0.08]), pick_right, 1.0),
                        wp(170, add(peg, [0.0, 0.0, -0.03]), pick_right, 1.0),
                        wp(220, add(peg, [0.0, 0.0, -0.03]), pick_right, 0.0),
                        wp(285, add(meet, [0.1, 0.0, lift_right]), pick_right, 0.0),
                        wp(340, add(meet, [0.05, 0.0, lift_right]), pick_right, 0.0),
                        wp(400, add(meet, [0.05, 0.0, lift_right]), pick_right, 0.0),
                    ],
                }
            }
        })
    }

    /// The 16-D end-effector action at step `t` (0-based, `t < 400`).
    pub fn action(&self, t: usize) -> [f64; 16] {
        let mut a = [0.0; 16];
        for (arm, traj) in [&self.left, &self.right].into_iter().enumerate() {
            let i = traj
                .iter()
                .rposition(|w| w.t <= t)
                .unwrap_or(0)
                .min(traj.len() - 2);
            let (c, n) = (&traj[i], &traj[i + 1]);
            let f = (t as f64 - c.t as f64) / (n.t - c.t) as f64;
            let lerp = |x: f64, y: f64| x + (y - x) * f;
            let o = arm * 8;
            for k in 0..3 {
                a[o + k] = lerp(c.xyz[k], n.xyz[k]);
            }
            for k in 0..4 {
                a[o + 3 + k] = lerp(c.quat[k], n.quat[k]);
            }
            a[o + 7] = lerp(c.gripper, n.gripper);
        }
        a
    }
}

/// gym-aloha's puppet gripper: finger position (m) to normalized 0 (closed) .. 1 (open).
pub fn normalize_gripper_position(x: f64) -> f64 {
    const OPEN: f64 = 0.05800;
    const CLOSE: f64 = 0.01844;
    (x - CLOSE) / (OPEN - CLOSE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternions_follow_pyquaternion() {
        let q = axis_angle([0.0, 1.0, 0.0], -60.0);
        assert!((q[0] - 30f64.to_radians().cos()).abs() < 1e-15);
        assert!((q[2] + 30f64.to_radians().sin()).abs() < 1e-15);
        // i * j = k
        assert_eq!(
            mul([0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]),
            [0.0, 0.0, 0.0, 1.0]
        );
    }

    #[test]
    fn actions_interpolate_between_waypoints() {
        let first = Obs {
            qpos: vec![0.0; 14],
            qvel: vec![0.0; 14],
            env_state: vec![0.1, 0.5, 0.05, 1.0, 0.0, 0.0, 0.0],
            mocap_left: Some(vec![-0.3, 0.5, 0.3, 1.0, 0.0, 0.0, 0.0]),
            mocap_right: Some(vec![0.3, 0.5, 0.3, 1.0, 0.0, 0.0, 0.0]),
            gripper_ctrl: Some(vec![0.0; 4]),
            reward: 0.0,
            images: Default::default(),
        };
        let p = Plan::new(Task::TransferCube, &first).unwrap();
        let a0 = p.action(0);
        assert_eq!(&a0[8..11], &[0.3, 0.5, 0.3]);
        // Halfway to "8 cm above the cube" at t = 45.
        let a = p.action(45);
        assert!((a[8] - 0.2).abs() < 1e-12 && (a[10] - (0.3 + 0.13) / 2.0).abs() < 1e-12);
        assert!((a[15] - 0.5).abs() < 1e-12);
        assert_eq!(p.action(399)[7], 0.0);
    }
}
