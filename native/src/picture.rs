//! Pictures a person would rather look at: PNG images, animated GIFs and line plots (loss curves),
//! all written atomically.

use std::path::Path;

use anyhow::{Context, Result};
use dexdeform_core::render::Image;

use crate::util::write_atomic;

/// Encode an RGB8 image as PNG bytes.
pub fn png_bytes(img: &Image) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, img.width as u32, img.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().context("PNG header")?;
        w.write_image_data(&img.rgb).context("PNG data")?;
    }
    Ok(out)
}

/// Write an RGB8 image as a PNG file.
pub fn save_png(img: &Image, path: &Path) -> Result<()> {
    write_atomic(path, &png_bytes(img)?).with_context(|| format!("writing {}", path.display()))
}

/// Write frames as an animated GIF (looping), `delay_cs` hundredths of a second per frame.
pub fn save_gif(frames: &[Image], delay_cs: u16, path: &Path) -> Result<()> {
    let first = frames.first().context("no frames to write")?;
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, first.width as u16, first.height as u16, &[])
            .context("GIF header")?;
        enc.set_repeat(gif::Repeat::Infinite).context("GIF loop")?;
        for (i, f) in frames.iter().enumerate() {
            anyhow::ensure!(
                f.width == first.width && f.height == first.height,
                "frame {i} is {}x{}, the first is {}x{}",
                f.width,
                f.height,
                first.width,
                first.height
            );
            let mut frame = gif::Frame::from_rgb_speed(f.width as u16, f.height as u16, &f.rgb, 10);
            frame.delay = delay_cs;
            enc.write_frame(&frame).with_context(|| format!("GIF frame {i}"))?;
        }
    }
    write_atomic(path, &out).with_context(|| format!("writing {}", path.display()))
}

/// One named series of a line plot.
pub struct Series<'a> {
    /// y values, one per x = 0, 1, 2, …
    pub values: &'a [f64],
    /// Colour, RGB.
    pub color: [u8; 3],
}

/// Render series as a line plot (linear x, linear or log y) with axes and tick marks. Legends are the
/// colours in order; the caller names them in the file name or a JSON beside it.
pub fn line_plot(series: &[Series<'_>], log_y: bool, width: usize, height: usize) -> Image {
    let mut img = Image { width, height, rgb: vec![255; width * height * 3] };
    let (l, r, t, b) = (62usize, 15usize, 15usize, 35usize);
    let tf = |v: f64| if log_y { v.max(1e-300).log10() } else { v };
    let finite: Vec<f64> =
        series.iter().flat_map(|s| s.values.iter().copied().filter(|v| v.is_finite())).collect();
    let n = series.iter().map(|s| s.values.len()).max().unwrap_or(0).max(2);
    let (mut lo, mut hi) =
        finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(tf(v)), b.max(tf(v))));
    if !lo.is_finite() || !hi.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        hi = lo + 1.0;
    }
    let pw = (width - l - r) as f64;
    let ph = (height - t - b) as f64;
    let to_px = |i: usize, v: f64| -> (f64, f64) {
        (l as f64 + pw * i as f64 / (n - 1) as f64, t as f64 + ph * (1.0 - (tf(v) - lo) / (hi - lo)))
    };
    // Axes and ticks.
    let grey = [90, 90, 90];
    draw_line(&mut img, (l as f64, t as f64), (l as f64, (height - b) as f64), grey);
    draw_line(&mut img, (l as f64, (height - b) as f64), ((width - r) as f64, (height - b) as f64), grey);
    for k in 0..=4 {
        let y = t as f64 + ph * k as f64 / 4.0;
        draw_line(&mut img, (l as f64 - 5.0, y), (l as f64, y), grey);
        let x = l as f64 + pw * k as f64 / 4.0;
        draw_line(&mut img, (x, (height - b) as f64), (x, (height - b) as f64 + 5.0), grey);
    }
    // Tick labels: y values (log scale: the value itself) and x indices.
    for k in 0..=4 {
        let y = t as f64 + ph * k as f64 / 4.0;
        let v = hi - (hi - lo) * k as f64 / 4.0;
        let label = tick_label(if log_y { 10f64.powf(v) } else { v });
        let w = label.len() * 8;
        draw_text(&mut img, &label, (l as isize - 7 - w as isize).max(0), y as isize - 5, grey);
        let i = ((n - 1) as f64 * k as f64 / 4.0).round() as usize;
        let x = l as f64 + pw * k as f64 / 4.0;
        let label = i.to_string();
        draw_text(&mut img, &label, x as isize - (label.len() * 4) as isize, (height - b) as isize + 9, grey);
    }
    for s in series {
        for i in 1..s.values.len() {
            let (a, c) = (s.values[i - 1], s.values[i]);
            if a.is_finite() && c.is_finite() {
                draw_line(&mut img, to_px(i - 1, a), to_px(i, c), s.color);
            }
        }
    }
    img
}

/// A tick value in at most 6 characters: fixed point for 0.01 ≤ |v| < 10⁴, else mantissa-e-exponent.
fn tick_label(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if (0.01..10_000.0).contains(&a) {
        let digits = if a >= 100.0 {
            0
        } else if a >= 10.0 {
            1
        } else if a >= 1.0 {
            2
        } else {
            3
        };
        format!("{v:.digits$}")
    } else {
        format!("{v:.0e}")
    }
}

/// 3×5 pixel glyphs (rows top to bottom, 3 bits each, left bit first) for digits, '.', '-' and 'e'.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        'e' => [0b000, 0b111, 0b111, 0b100, 0b111],
        '+' => [0b000, 0b010, 0b111, 0b010, 0b000],
        '/' => [0b001, 0b001, 0b010, 0b100, 0b100],
        ':' => [0b000, 0b010, 0b000, 0b010, 0b000],
        '(' => [0b001, 0b010, 0b010, 0b010, 0b001],
        ')' => [0b100, 0b010, 0b010, 0b010, 0b100],
        '%' => [0b101, 0b001, 0b010, 0b100, 0b101],
        '=' => [0b000, 0b111, 0b000, 0b111, 0b000],
        '_' => [0b000, 0b000, 0b000, 0b000, 0b111],
        c if c.is_ascii_alphabetic() => letter(c.to_ascii_uppercase()),
        _ => return None,
    })
}

/// 3×5 glyphs of the capital letters (lower case is drawn in capitals, but for the `e` above).
fn letter(c: char) -> [u8; 5] {
    const L: [[u8; 5]; 26] = [
        [0b010, 0b101, 0b111, 0b101, 0b101], // A
        [0b110, 0b101, 0b110, 0b101, 0b110], // B
        [0b011, 0b100, 0b100, 0b100, 0b011], // C
        [0b110, 0b101, 0b101, 0b101, 0b110], // D
        [0b111, 0b100, 0b110, 0b100, 0b111], // E
        [0b111, 0b100, 0b110, 0b100, 0b100], // F
        [0b011, 0b100, 0b101, 0b101, 0b011], // G
        [0b101, 0b101, 0b111, 0b101, 0b101], // H
        [0b111, 0b010, 0b010, 0b010, 0b111], // I
        [0b001, 0b001, 0b001, 0b101, 0b010], // J
        [0b101, 0b101, 0b110, 0b101, 0b101], // K
        [0b100, 0b100, 0b100, 0b100, 0b111], // L
        [0b101, 0b111, 0b111, 0b101, 0b101], // M
        [0b110, 0b101, 0b101, 0b101, 0b101], // N
        [0b010, 0b101, 0b101, 0b101, 0b010], // O
        [0b110, 0b101, 0b110, 0b100, 0b100], // P
        [0b010, 0b101, 0b101, 0b110, 0b011], // Q
        [0b110, 0b101, 0b110, 0b101, 0b101], // R
        [0b011, 0b100, 0b010, 0b001, 0b110], // S
        [0b111, 0b010, 0b010, 0b010, 0b010], // T
        [0b101, 0b101, 0b101, 0b101, 0b111], // U
        [0b101, 0b101, 0b101, 0b101, 0b010], // V
        [0b101, 0b101, 0b111, 0b111, 0b101], // W
        [0b101, 0b101, 0b010, 0b101, 0b101], // X
        [0b101, 0b101, 0b010, 0b010, 0b010], // Y
        [0b111, 0b001, 0b010, 0b100, 0b111], // Z
    ];
    L[(c as u8 - b'A') as usize]
}

/// One group of a bar chart: a label under it and one value (with an error bar) per series.
pub struct BarGroup<'a> {
    /// Label drawn under the group.
    pub label: &'a str,
    /// (value, half-width of its error bar) per series; `None` draws no bar (no number).
    pub bars: Vec<Option<(f64, f64)>>,
}

/// A grouped bar chart on a fixed y range `[0, y_max]` with numbered ticks, a title on top, group
/// labels under the x axis and each bar's value above it. Series colours in order; the caller names
/// them (the title or a legend beside the file).
pub fn bar_chart(
    title: &str,
    groups: &[BarGroup<'_>],
    colors: &[[u8; 3]],
    y_max: f64,
    width: usize,
    height: usize,
) -> Image {
    let mut img = Image { width, height, rgb: vec![255; width * height * 3] };
    let (l, r, t, b) = (62usize, 15usize, 40usize, 40usize);
    let grey = [90, 90, 90];
    let pw = (width - l - r) as f64;
    let ph = (height - t - b) as f64;
    let y_px = |v: f64| t as f64 + ph * (1.0 - (v / y_max).clamp(0.0, 1.0));
    draw_text(&mut img, title, l as isize, 12, [30, 30, 30]);
    draw_line(&mut img, (l as f64, t as f64), (l as f64, (height - b) as f64), grey);
    draw_line(&mut img, (l as f64, (height - b) as f64), ((width - r) as f64, (height - b) as f64), grey);
    for k in 0..=4 {
        let v = y_max * k as f64 / 4.0;
        let y = y_px(v);
        draw_line(&mut img, (l as f64 - 5.0, y), (l as f64, y), grey);
        let label = tick_label(v);
        draw_text(&mut img, &label, (l as isize - 7 - 8 * label.len() as isize).max(0), y as isize - 5, grey);
    }
    let gw = pw / groups.len().max(1) as f64;
    for (gi, g) in groups.iter().enumerate() {
        let x0 = l as f64 + gw * gi as f64;
        let lw = 8 * g.label.chars().count() as isize;
        draw_text(&mut img, g.label, (x0 + gw / 2.0) as isize - lw / 2, (height - b) as isize + 10, grey);
        let n = g.bars.len().max(1) as f64;
        let bw = (gw * 0.8 / n).max(1.0);
        for (si, bar) in g.bars.iter().enumerate() {
            let Some((v, e)) = *bar else { continue };
            let c = colors[si % colors.len().max(1)];
            let xa = x0 + gw * 0.1 + bw * si as f64;
            let (top, base) = (y_px(v.max(0.0)), y_px(0.0));
            for x in xa.round() as isize..(xa + bw - 2.0).round() as isize {
                for y in top.round() as isize..=base.round() as isize {
                    put(&mut img, x, y, c);
                }
            }
            let xm = xa + (bw - 2.0) / 2.0;
            if e > 0.0 {
                draw_line(&mut img, (xm, y_px(v - e)), (xm, y_px(v + e)), [20, 20, 20]);
            }
            let label = format!("{v:.2}");
            let lw = 8 * label.len() as isize;
            draw_text(&mut img, &label, xm as isize - lw / 2, top as isize - 13, [20, 20, 20]);
        }
    }
    img
}

/// Draw `text` with its top-left corner at `(x, y)`, glyphs scaled 2×, 8 pixels a character.
fn draw_text(img: &mut Image, text: &str, x: isize, y: isize, c: [u8; 3]) {
    for (i, ch) in text.chars().enumerate() {
        let Some(g) = glyph(ch) else { continue };
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) == 0 {
                    continue;
                }
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    put(img, x + i as isize * 8 + col as isize * 2 + dx, y + row as isize * 2 + dy, c);
                }
            }
        }
    }
}

fn draw_line(img: &mut Image, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for s in 0..=steps {
        let u = s as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * u, a.1 + (b.1 - a.1) * u);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            put(img, x.round() as isize + dx, y.round() as isize + dy, c);
        }
    }
}

/// Set pixel `(x, y)` to `c` where it lies inside the image.
fn put(img: &mut Image, x: isize, y: isize, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let k = (y as usize * img.width + x as usize) * 3;
        img.rgb[k..k + 3].copy_from_slice(&c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plot_draws_the_series_colour_and_png_decodes() {
        let v: Vec<f64> = (0..50).map(|i| 1.0 / (1.0 + i as f64)).collect();
        let img = line_plot(&[Series { values: &v, color: [200, 30, 30] }], true, 320, 200);
        let red = img.rgb.chunks(3).filter(|p| p == &[200, 30, 30]).count();
        assert!(red > 200, "{red} red pixels");
        // The tick labels are drawn: the left margin holds grey label pixels.
        let grey = (0..img.height)
            .flat_map(|y| (0..50).map(move |x| (y, x)))
            .filter(|&(y, x)| img.rgb[(y * 320 + x) * 3..][..3] == [90, 90, 90])
            .count();
        assert!(grey > 100, "{grey} label pixels");
        assert_eq!(tick_label(8.4312), "8.43");
        assert_eq!(tick_label(0.000123), "1e-4");
        assert_eq!(tick_label(-2.5), "-2.50");
        let bytes = png_bytes(&img).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes.clone()));
        let reader = dec.read_info().unwrap();
        assert_eq!(reader.info().width, 320);
    }

    #[test]
    fn bar_chart_draws_each_bar_to_its_height_and_the_labels() {
        let groups = [
            BarGroup { label: "TrajOpt", bars: vec![Some((0.5, 0.1)), Some((1.0, 0.0))] },
            BarGroup { label: "DexDeform", bars: vec![Some((0.25, 0.0)), None] },
        ];
        let (blue, red) = ([40, 80, 200], [200, 40, 40]);
        let img = bar_chart("Folding", &groups, &[blue, red], 1.0, 400, 300);
        let count = |c: [u8; 3]| img.rgb.chunks(3).filter(|p| *p == c).count();
        // Bar areas are proportional to the values: blue 0.5 + 0.25, red 1.0 (the same width).
        let (b, r) = (count(blue) as f64, count(red) as f64);
        assert!((b / r - 0.75).abs() < 0.05, "blue {b} red {r}");
        // Letters are drawn: the label row under the axis holds text pixels.
        let grey = (262..275)
            .flat_map(|y| (0..400).map(move |x| (y, x)))
            .filter(|&(y, x)| img.rgb[(y * 400 + x) * 3..][..3] == [90, 90, 90])
            .count();
        assert!(grey > 100, "{grey} label pixels");
        assert_eq!(letter('D'), [0b110, 0b101, 0b101, 0b101, 0b110]);
        assert!(glyph('x').is_some() && glyph('~').is_none());
    }
}
