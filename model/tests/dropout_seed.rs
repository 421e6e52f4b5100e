//! The dropout mask follows the backend's seed. Alone in its own process: the backend's
//! generator is process-wide, and a test drawing from it in parallel (any random init) would
//! land between `seed` and the draw. The test runs this test binary again with only itself.

use act_model::cpu::dropout::dropout;
use burn::nn::DropoutConfig;
use burn::tensor::{Device, Tensor};

fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

/// Set in the child process that runs the test alone.
const ALONE: &str = "ACT_RS_TEST_ALONE";

#[test]
fn dropout_follows_the_seed_and_passes_the_mask_back() {
    if std::env::var_os(ALONE).is_none() {
        // libtest names a test by its module path under the crate root.
        let module = module_path!().split_once("::").map_or("", |(_, m)| m);
        let name = format!("{module}::dropout_follows_the_seed_and_passes_the_mask_back");
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", &name, "--test-threads=1", "--nocapture"])
            .env(ALONE, "1")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && stdout.contains("1 passed"),
            "alone: {}\n{stdout}{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        return;
    }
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
