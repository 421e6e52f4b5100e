//! The ACT guide's "good training loss, poor real-world performance": the camera pipeline at
//! deployment differs from the one the policy was trained on. Two checks on the frames a policy
//! is given, each warning once per camera:
//! - the frame's aspect ratio differs from the checkpoint's by more than 2%: resizing distorts
//!   the image (crop or pad it to the checkpoint's aspect instead);
//! - over the first 50 frames, a channel's mean lies more than 3 std from the training images'
//!   mean in the checkpoint's normalization stats (exposure, white balance, BGR for RGB).
//!
//! `act-infer serve` keeps one per connection (the warnings go to the log and into the replies'
//! `warnings`), `act-eval rollout` one per run (the log and eval.json).

use std::collections::BTreeMap;

use crate::checkpoint::CameraShapes;
use crate::policy::{Image, Observation, Pixels, Policy};

/// The largest relative difference of aspect ratios that is not a distortion.
pub const ASPECT_TOLERANCE: f64 = 0.02;
/// Frames averaged before the channel means are judged.
pub const MEAN_FRAMES: usize = 50;
/// How many of the training images' std a channel mean may lie from theirs.
pub const MEAN_STDS: f64 = 3.0;

/// One camera's expectations and what its frames have shown so far.
#[derive(Debug, Clone)]
struct Camera {
    /// Checkpoint [C, H, W].
    chw: [usize; 3],
    /// The training images' per-channel mean and std (MEAN_STD normalization only).
    stats: Option<([f64; 3], [f64; 3])>,
    aspect_warned: bool,
    sums: [f64; 3],
    frames: usize,
    mean_judged: bool,
}

/// The frame checks of one connection or run.
#[derive(Debug, Clone)]
pub struct CameraCheck {
    cameras: BTreeMap<String, Camera>,
}

impl CameraCheck {
    /// For `cameras`, with each camera's training mean and std per channel where the checkpoint
    /// normalizes it by MEAN_STD.
    pub fn new(
        cameras: &CameraShapes,
        stats: impl Fn(&str) -> Option<([f64; 3], [f64; 3])>,
    ) -> Self {
        Self {
            cameras: cameras
                .iter()
                .map(|(key, chw)| {
                    let cam = Camera {
                        chw: *chw,
                        stats: stats(key),
                        aspect_warned: false,
                        sums: [0.0; 3],
                        frames: 0,
                        mean_judged: false,
                    };
                    (key.clone(), cam)
                })
                .collect(),
        }
    }

    /// The checks of the frames given to `policy`, with each camera's training mean and std
    /// where its checkpoint normalizes the camera by MEAN_STD.
    pub fn for_policy(policy: &Policy) -> Self {
        Self::new(policy.cameras(), |key| {
            let a = policy.input_normalization(key)?;
            // MEAN_STD is `(x - mean) / (std + eps)`: sub and div, nothing else.
            let mean_std = !a.is_identity()
                && a.mul.iter().all(|&m| m == 1.0)
                && a.add.iter().all(|&v| v == 0.0);
            if !mean_std || a.sub.len() < 3 {
                return None;
            }
            let three = |v: &[f32]| [v[0] as f64, v[1] as f64, v[2] as f64];
            Some((three(&a.sub), three(&a.div)))
        })
    }

    /// Looks at one observation's frames; returns the warnings it raised (each at most once per
    /// camera over the check's life).
    pub fn observe(&mut self, obs: &Observation) -> Vec<String> {
        let mut out = Vec::new();
        for (key, cam) in &mut self.cameras {
            let Some(img) = obs.images.get(key) else {
                continue;
            };
            let [_, h, w] = cam.chw;
            if !cam.aspect_warned && img.height > 0 && h > 0 {
                let got = img.width as f64 / img.height as f64;
                let want = w as f64 / h as f64;
                if (got / want - 1.0).abs() > ASPECT_TOLERANCE {
                    cam.aspect_warned = true;
                    out.push(format!(
                        "`{key}`: frames of {}x{} (aspect {got:.3}) for a checkpoint trained on {w}x{h} (aspect {want:.3}): resizing distorts them; crop or pad to the checkpoint's aspect instead",
                        img.width, img.height
                    ));
                }
            }
            if cam.mean_judged {
                continue;
            }
            let Some((mean, std)) = cam.stats else {
                continue;
            };
            let m = channel_means(img);
            for (s, v) in cam.sums.iter_mut().zip(m) {
                *s += v;
            }
            cam.frames += 1;
            if cam.frames < MEAN_FRAMES {
                continue;
            }
            cam.mean_judged = true;
            let n = cam.frames as f64;
            let off: Vec<String> = (0..3)
                .filter_map(|c| {
                    let got = cam.sums[c] / n;
                    let d = (got - mean[c]).abs() / std[c].max(1e-6);
                    (d > MEAN_STDS).then(|| {
                        format!(
                            "channel {c} mean {got:.3} against the training images' {:.3} ({d:.1} std)",
                            mean[c]
                        )
                    })
                })
                .collect();
            if !off.is_empty() {
                out.push(format!(
                    "`{key}`: over the first {MEAN_FRAMES} frames, {}: the camera pipeline differs from training (exposure, white balance, RGB/BGR order)",
                    off.join(", ")
                ));
            }
        }
        out
    }
}

/// Each channel's mean in [0, 1].
fn channel_means(img: &Image) -> [f64; 3] {
    let mut s = [0f64; 3];
    let n = (img.height * img.width).max(1) as f64;
    match &img.pixels {
        Pixels::Rgb8(rgb) => {
            for px in rgb.chunks_exact(3) {
                for c in 0..3 {
                    s[c] += px[c] as f64;
                }
            }
            s.map(|v| v / 255.0 / n)
        }
        Pixels::Chw32(chw) => {
            let plane = img.height * img.width;
            for (c, sum) in s.iter_mut().enumerate() {
                *sum = chw[c * plane..(c + 1) * plane]
                    .iter()
                    .map(|&v| v as f64)
                    .sum();
            }
            s.map(|v| v / n)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(key: &str, img: Image) -> Observation {
        let mut o = Observation::default();
        o.images.insert(key.into(), img);
        o
    }

    /// A 4:3 checkpoint fed 16:9 frames warns once; 1% off does not. Frames far darker than
    /// the training images warn once after 50 frames; frames at the training mean never do.
    #[test]
    fn distorted_and_off_color_frames_warn_once() {
        let key = "observation.images.top";
        let cams = vec![(key.to_string(), [3, 480, 640])];
        let stats = |_: &str| Some(([0.5, 0.5, 0.5], [0.1, 0.1, 0.1]));
        let mut check = CameraCheck::new(&cams, stats);
        let wide = Image::rgb8(360, 640, vec![128; 360 * 640 * 3]);
        let w = check.observe(&obs(key, wide.clone()));
        assert!(w.len() == 1 && w[0].contains("distorts"), "{w:?}");
        assert!(check.observe(&obs(key, wide)).is_empty(), "warned twice");

        let mut fine = CameraCheck::new(&cams, stats);
        let near = Image::rgb8(480, 646, vec![128; 480 * 646 * 3]);
        for _ in 0..2 * MEAN_FRAMES {
            assert!(fine.observe(&obs(key, near.clone())).is_empty());
        }

        let mut dark = CameraCheck::new(&cams, stats);
        let img = Image::rgb8(48, 64, vec![10; 48 * 64 * 3]);
        let mut warnings = Vec::new();
        for _ in 0..2 * MEAN_FRAMES {
            warnings.extend(dark.observe(&obs(key, img.clone())));
        }
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].contains("channel 0 mean 0.039"),
            "{}",
            warnings[0]
        );
    }
}
