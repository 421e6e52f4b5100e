//! The dropout mask follows the backend's seed. Alone in its own test binary: the backend's
//! generator is process-wide, and a test drawing from it in parallel (any random init) would
//! land between `seed` and the draw.

use act_model::cpu::dropout::dropout;
use burn::nn::DropoutConfig;
use burn::tensor::{Device, Tensor};

fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn dropout_follows_the_seed_and_passes_the_mask_back() {
    let device = Device::flex().autodiff();
    let d = DropoutConfig::new(0.25).init();
    let x = Tensor::<2>::ones([64, 300], &device).require_grad();
    device.seed(5);
    let y = dropout(&d, x.clone());
    device.seed(5);
    let y2 = dropout(&d, x.clone());
    let yv = vals(y.clone());
    assert_eq!(yv, vals(y2));
    device.seed(6);
    let y3 = vals(dropout(&d, x.clone()));
    assert_ne!(yv, y3);
    let scale = (1.0 / 0.75) as f32;
    assert!(yv.iter().all(|&v| v == 0.0 || v == scale));
    let kept = yv.iter().filter(|&&v| v != 0.0).count() as f64 / yv.len() as f64;
    assert!((kept - 0.75).abs() < 0.02, "kept {kept}");
    // d(sum y)/dx is the mask itself.
    let g = y.sum().backward();
    let gx = vals(x.grad(&g).unwrap());
    assert_eq!(gx, yv);
}
