//! Loss curves as PNG: lines drawn into an RGB buffer (log-scale y), written with the `png` crate.

use std::path::Path;

use anyhow::{Context, Result};

const W: usize = 640;
const H: usize = 400;
const MARGIN: usize = 40;

fn put(img: &mut [u8], x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
        let i = (y as usize * W + x as usize) * 3;
        img[i..i + 3].copy_from_slice(&c);
    }
}

fn line(img: &mut [u8], (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
    // Bresenham.
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let (mut x, mut y, mut err) = (x0, y0, dx + dy);
    loop {
        put(img, x, y, c);
        put(img, x, y + 1, c);
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// One curve: (step, loss) points and an RGB colour.
pub type Series<'a> = (&'a [(u64, f32)], [u8; 3]);

/// Plot series of (step, loss) — e.g. training in blue, validation in orange — on shared axes with a
/// log-scale loss axis and faint decade lines, and write `path` atomically.
pub fn loss_curves(path: &Path, series: &[Series]) -> Result<()> {
    let mut img = vec![255u8; W * H * 3];
    let pts: Vec<(u64, f32)> =
        series.iter().flat_map(|(s, _)| s.iter().copied()).filter(|p| p.1 > 0.0 && p.1.is_finite()).collect();
    if !pts.is_empty() {
        let xmax = pts.iter().map(|p| p.0).max().unwrap_or(1).max(1) as f64;
        let lmin = pts.iter().map(|p| f64::from(p.1).log10()).fold(f64::INFINITY, f64::min).floor();
        let lmax = pts
            .iter()
            .map(|p| f64::from(p.1).log10())
            .fold(f64::NEG_INFINITY, f64::max)
            .ceil()
            .max(lmin + 1.0);
        let (pw, ph) = ((W - 2 * MARGIN) as f64, (H - 2 * MARGIN) as f64);
        let map = |s: u64, v: f32| -> (i64, i64) {
            let x = MARGIN as f64 + pw * s as f64 / xmax;
            let y = MARGIN as f64 + ph * (1.0 - (f64::from(v).log10() - lmin) / (lmax - lmin));
            (x.round() as i64, y.round() as i64)
        };
        let mut d = lmin;
        while d <= lmax {
            let y = (MARGIN as f64 + ph * (1.0 - (d - lmin) / (lmax - lmin))).round() as i64;
            line(&mut img, (MARGIN as i64, y), ((W - MARGIN) as i64, y), [225, 225, 225]);
            d += 1.0;
        }
        let (l, b) = (MARGIN as i64, (H - MARGIN) as i64);
        line(&mut img, (l, MARGIN as i64), (l, b), [0, 0, 0]);
        line(&mut img, (l, b), ((W - MARGIN) as i64, b), [0, 0, 0]);
        for (s, c) in series {
            let v: Vec<(i64, i64)> =
                s.iter().filter(|p| p.1 > 0.0 && p.1.is_finite()).map(|p| map(p.0, p.1)).collect();
            for w in v.windows(2) {
                line(&mut img, w[0], w[1], *c);
            }
            if v.len() == 1 {
                line(&mut img, v[0], v[0], *c);
            }
        }
    }
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, W as u32, H as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().context("PNG header")?;
        wr.write_image_data(&img).context("PNG data")?;
    }
    crate::util::write_atomic(path, &bytes)
}
