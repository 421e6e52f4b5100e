//! JPEG decode time of the two decoders act-data has (jpeg-decoder, the image crate's zune-jpeg)
//! on one file, and how far apart their pixels are.
//!
//!     cargo run -p act-data --example time_jpeg -- FILE.jpg [N [REFERENCE.rgb]]

use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let bytes = std::fs::read(
        args.first()
            .ok_or_else(|| anyhow::anyhow!("usage: time_jpeg FILE [N]"))?,
    )?;
    let n: usize = args.get(1).map_or(Ok(50), |s| s.parse())?;
    let t = Instant::now();
    let mut a = Vec::new();
    for _ in 0..n {
        a = jpeg_decoder::Decoder::new(&bytes[..]).decode()?;
    }
    let jd = t.elapsed().as_secs_f64() / n as f64;
    let t = Instant::now();
    let mut b = Vec::new();
    for _ in 0..n {
        b = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)?
            .into_rgb8()
            .into_raw();
    }
    let zj = t.elapsed().as_secs_f64() / n as f64;
    let diff: Vec<u8> = a.iter().zip(&b).map(|(x, y)| x.abs_diff(*y)).collect();
    let mean = diff.iter().map(|&d| d as f64).sum::<f64>() / diff.len() as f64;
    // Against a reference decode (PIL's libjpeg-turbo) where one is given as raw RGB.
    if let Some(reference) = args.get(2) {
        let r = std::fs::read(reference)?;
        for (name, px) in [("jpeg-decoder", &a), ("zune-jpeg", &b)] {
            let d: Vec<u8> = px.iter().zip(&r).map(|(x, y)| x.abs_diff(*y)).collect();
            let m = d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64;
            println!(
                "{name} against the reference: mean abs {m:.3}, max {}",
                d.iter().max().unwrap_or(&0)
            );
        }
    }
    println!(
        "jpeg-decoder {:.2} ms, image (zune-jpeg) {:.2} ms; mean abs diff {mean:.3}, max {}",
        jd * 1e3,
        zj * 1e3,
        diff.iter().max().unwrap_or(&0)
    );
    Ok(())
}
