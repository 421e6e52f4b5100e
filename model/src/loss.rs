//! ACT's loss, as LeRobot computes it since PR #3442 (2026-04): the L1 error summed over the valid
//! (non-padded) steps and divided by the number of valid entries, plus `kl_weight` times the KL
//! divergence of the latent from N(0, I), summed over latent dimensions and averaged over the batch.

use burn::tensor::{Bool, Tensor};

use crate::cvae::Latent;

#[derive(Debug, Clone)]
pub struct ActLoss {
    pub loss: Tensor<1>,
    pub l1: Tensor<1>,
    /// None without the VAE.
    pub kld: Option<Tensor<1>>,
}

/// The latent's KL divergence from N(0, I) in nats, summed over the latent dimensions and
/// averaged over the batch: LeRobot's `mean_kld` (its `kld_loss`), `[1]`.
pub fn kl_divergence(l: &Latent) -> Tensor<1> {
    let lv = l.log_sigma_x2.clone();
    let per = (lv.clone() + 1.0 - l.mu.clone().powi_scalar(2) - lv.exp()) * -0.5;
    per.sum_dim(1).mean()
}

/// `target`, `pred`: `[B, chunk, A]`; `action_is_pad`: `[B, chunk]`.
pub fn act_loss(
    target: Tensor<3>,
    pred: Tensor<3>,
    action_is_pad: Tensor<2, Bool>,
    latent: Option<&Latent>,
    kl_weight: f64,
) -> ActLoss {
    let [b, s, a] = pred.dims();
    let valid = action_is_pad.bool_not().float().reshape([b, s, 1]);
    let abs = (target - pred).abs() * valid.clone();
    let n_valid = (valid.sum() * a as f32).clamp_min(1.0);
    let l1 = abs.sum() / n_valid;
    let kld = latent.map(kl_divergence);
    let loss = match &kld {
        Some(k) => l1.clone() + k.clone() * kl_weight,
        None => l1.clone(),
    };
    ActLoss { loss, l1, kld }
}
