//! Fixed position embeddings: the 1-D sinusoid table of the VAE encoder and DETR's 2-D sine
//! embedding of the image feature map, exactly as LeRobot computes them.

use burn::tensor::{Device, Tensor, TensorData};

/// `create_sinusoidal_pos_embedding`: `[num_positions, dimension]`, angle `pos / 10000^(2*(j//2)/d)`,
/// sin on even j, cos on odd j (computed in f64 as numpy does, then cast).
pub fn sinusoid_table(num_positions: usize, dimension: usize, device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(num_positions * dimension);
    for pos in 0..num_positions {
        for j in 0..dimension {
            let angle = pos as f64 / 10000f64.powf(2.0 * (j / 2) as f64 / dimension as f64);
            v.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    Tensor::from_data(TensorData::new(v, [num_positions, dimension]), device)
}

/// `ACTSinusoidalPositionEmbedding2d(dimension)` for an `h x w` feature map: `[2*dimension, h, w]`,
/// the y half first. Positions run 1..=H (and 1..=W), normalized by (last + 1e-6) to (0, 2π];
/// computed in f32 like LeRobot.
pub fn sine_2d(dimension: usize, h: usize, w: usize, device: &Device) -> Tensor<3> {
    let two_pi = 2.0 * std::f32::consts::PI;
    let eps = 1e-6f32;
    let inv_freq: Vec<f32> = (0..dimension)
        .map(|i| 10000f32.powf((2 * (i / 2)) as f32 / dimension as f32))
        .collect();
    let mut out = vec![0f32; 2 * dimension * h * w];
    for y in 0..h {
        for x in 0..w {
            let ye = (y + 1) as f32 / (h as f32 + eps) * two_pi;
            let xe = (x + 1) as f32 / (w as f32 + eps) * two_pi;
            for i in 0..dimension {
                let (ay, ax) = (ye / inv_freq[i], xe / inv_freq[i]);
                // stack(sin(even), cos(odd)).flatten interleaves: channel 2k = sin(a_2k), 2k+1 = cos(a_2k+1).
                let (vy, vx) = if i % 2 == 0 {
                    (ay.sin(), ax.sin())
                } else {
                    (ay.cos(), ax.cos())
                };
                out[(i * h + y) * w + x] = vy;
                out[((dimension + i) * h + y) * w + x] = vx;
            }
        }
    }
    Tensor::from_data(TensorData::new(out, [2 * dimension, h, w]), device)
}
