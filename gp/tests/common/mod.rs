//! The raster scan the incremental models' tests stream, pixel by pixel. Each test crate
//! includes this module and uses its own subset of it.
#![allow(dead_code)]

use faer::Mat;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Pixels per line.
pub const WIDTH: usize = 24;

/// Pixel `k` of a raster scan `WIDTH` wide: position and a smooth value plus noise.
pub fn pixel(k: usize, rng: &mut ChaCha8Rng) -> ([f64; 2], f64) {
    let (x, y) = ((k % WIDTH) as f64, (k / WIDTH) as f64);
    let v = 0.4 + 0.2 * (x / 4.0).sin() * (y / 3.0).cos() + 0.01 * rng.random::<f64>();
    ([x, y], v)
}

/// The rest of line `line` from `from` and the whole next line.
pub fn test_inputs(line: usize, from: usize) -> Mat<f64> {
    let n = (WIDTH - from) + WIDTH;
    Mat::from_fn(n, 2, |i, j| {
        let k = line * WIDTH + from + i;
        if j == 0 {
            (k % WIDTH) as f64
        } else {
            (k / WIDTH) as f64
        }
    })
}

pub fn max_gap(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max)
}
