//! Pictures of rasters: hillshade blended with a perceptual colour map, a
//! colour bar in metres and a scale bar, written as PNG.
//!
//! The map is drawn cell by cell into an RGB buffer (nearest-neighbour
//! upscaling for small rasters, area-averaged downscaling for large ones);
//! text and bars are drawn with `plotters` using the DejaVu Sans Mono font
//! embedded in the crate, so rendering needs no system fonts.

use crate::canvas::Canvas;
use crate::error::{Error, Result};
use crate::gradient::sobel;
use crate::io::write_atomic;
use crate::raster::Raster;
use crate::resample::resample_area;
use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::Path;
use std::sync::OnceLock;

/// The embedded font (DejaVu Sans Mono), for plotters and [`crate::canvas`].
pub(crate) static FONT: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSansMono.ttf");

/// The font family name registered with plotters.
pub const FONT_FAMILY: &str = "marsloc-mono";

/// Registers the embedded font with plotters once per process; every picture
/// marsloc draws uses [`FONT_FAMILY`].
pub fn ensure_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        // The font is compiled in; parsing it cannot fail at run time unless
        // the file in the repository is corrupt, which the tests catch.
        let _ = plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, FONT);
    });
}

/// Options for [`render_dem`].
#[derive(Debug, Clone)]
pub struct RenderOptions {
    /// Longest side of the map in pixels; rasters are scaled to fit it.
    pub max_size_px: usize,
    /// Shortest side below which small rasters are enlarged.
    pub min_size_px: usize,
    /// Sun azimuth, degrees clockwise from north.
    pub sun_azimuth_deg: f64,
    /// Sun elevation above the horizon, degrees.
    pub sun_elevation_deg: f64,
    /// Vertical exaggeration of the hillshade.
    pub z_factor: f64,
    /// Title printed above the map.
    pub title: String,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            max_size_px: 1200,
            min_size_px: 400,
            sun_azimuth_deg: 315.0,
            sun_elevation_deg: 45.0,
            z_factor: 1.0,
            title: String::new(),
        }
    }
}

/// Hillshade in [0, 1] (NaN where the slope is undefined), Horn's method on
/// the Sobel gradients.
pub fn hillshade(
    raster: &Raster,
    azimuth_deg: f64,
    elevation_deg: f64,
    z_factor: f64,
) -> Result<Vec<f32>> {
    let g = sobel(raster)?;
    let t = raster.transform();
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    // Light direction: x east, y north, z up.
    let l = [az.sin() * el.cos(), az.cos() * el.cos(), el.sin()];
    let kx = z_factor / (8.0 * t.pixel_width());
    let ky = z_factor / (8.0 * t.pixel_height());
    Ok(g.gx
        .data()
        .iter()
        .zip(g.gy.data())
        .map(|(&gx, &gy)| {
            let dzdx = f64::from(gx) * kx;
            let dzdn = -f64::from(gy) * ky; // rows grow southward
            let n = [-dzdx, -dzdn, 1.0];
            let norm = (n[0] * n[0] + n[1] * n[1] + 1.0).sqrt();
            (((n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) / norm).max(0.0)) as f32
        })
        .collect())
}

fn nice_step(range: f64, target: usize) -> f64 {
    let raw = range / target.max(1) as f64;
    if !(raw > 0.0 && raw.is_finite()) {
        return 1.0;
    }
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = if f < 1.5 {
        1.0
    } else if f < 3.0 {
        2.0
    } else if f < 7.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

fn fmt_metres(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

/// An RGB image in memory.
#[derive(Debug, Clone)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Pixels, row-major, 3 bytes each.
    pub pixels: Vec<u8>,
}

impl RgbImage {
    /// Encodes the image as PNG bytes.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let img =
            image::RgbImage::from_raw(self.width as u32, self.height as u32, self.pixels.clone())
                .ok_or_else(|| Error::invalid("image buffer size mismatch"))?;
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)
            .map_err(|e| Error::invalid(format!("PNG encoding failed: {e}")))?;
        Ok(out.into_inner())
    }

    /// Writes the image as a PNG file (atomically).
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<()> {
        write_atomic(path, &self.to_png()?)
    }
}

/// The map colour of a normalised elevation `t` in [0, 1], shaded by `shade`
/// in [0, 1]: a multiply blend that keeps 40 % of the colour in full shadow.
fn shaded_colour(t: f64, shade: f32) -> [u8; 3] {
    let c = colorous::VIRIDIS.eval_continuous(t.clamp(0.0, 1.0));
    let k = 0.4 + 0.6 * f64::from(shade);
    [c.r, c.g, c.b].map(|v| (f64::from(v) * k).round().clamp(0.0, 255.0) as u8)
}

/// Where a rendered map lies in its picture, to draw world-placed marks on it.
#[derive(Debug, Clone, Copy)]
pub struct MapPlacement {
    left: f64,
    top: f64,
    origin_x: f64,
    origin_y: f64,
    px_per_m_x: f64,
    px_per_m_y: f64,
}

impl MapPlacement {
    /// Picture coordinates (pixels) of a world point.
    pub fn to_px(&self, x: f64, y: f64) -> (i32, i32) {
        (
            (self.left + (x - self.origin_x) * self.px_per_m_x).round() as i32,
            (self.top + (self.origin_y - y) * self.px_per_m_y).round() as i32,
        )
    }
}

/// A polyline or closed outline in world coordinates, drawn over a map.
#[derive(Debug, Clone)]
pub struct Overlay {
    /// World points.
    pub points: Vec<(f64, f64)>,
    /// Close the outline back to its first point.
    pub closed: bool,
    /// RGB colour.
    pub color: [u8; 3],
    /// Line width, pixels.
    pub width: u32,
}

impl Overlay {
    /// The outline of the square of side `2 * half` centred on `centre`
    /// (a local map's footprint, a search window).
    pub fn square(centre: (f64, f64), half: f64, color: [u8; 3], width: u32) -> Self {
        let (x, y) = centre;
        Self {
            points: vec![
                (x - half, y - half),
                (x + half, y - half),
                (x + half, y + half),
                (x - half, y + half),
            ],
            closed: true,
            color,
            width,
        }
    }
}

/// Draws world-placed lines over a picture made by [`render_dem_placed`].
pub fn draw_overlays(
    img: &mut RgbImage,
    placement: &MapPlacement,
    overlays: &[Overlay],
) -> Result<()> {
    let (w, h) = (img.width as u32, img.height as u32);
    let area = Canvas::with_buffer(&mut img.pixels, (w, h)).into_drawing_area();
    for o in overlays {
        let mut pts: Vec<(i32, i32)> = o
            .points
            .iter()
            .map(|&(x, y)| placement.to_px(x, y))
            .collect();
        if o.closed && !pts.is_empty() {
            pts.push(pts[0]);
        }
        let style = RGBColor(o.color[0], o.color[1], o.color[2]).stroke_width(o.width);
        area.draw(&PathElement::new(pts, style))
            .map_err(|e| Error::invalid(format!("drawing failed: {e:?}")))?;
    }
    area.present()
        .map_err(|e| Error::invalid(format!("drawing failed: {e:?}")))?;
    Ok(())
}

/// A labelled point drawn over a map: a ring, and its label in the legend.
#[derive(Debug, Clone)]
pub struct Mark {
    /// World position.
    pub x: f64,
    /// World position.
    pub y: f64,
    /// Ring radius, pixels; marks at one place stay apart by their radii.
    pub radius: u32,
    /// RGB colour.
    pub color: [u8; 3],
    /// The legend's words for it.
    pub label: String,
}

/// Draws rings at world positions over a picture made by
/// [`render_dem_placed`], with a legend of their labels in the map's
/// top-left corner.
pub fn draw_marks(img: &mut RgbImage, placement: &MapPlacement, marks: &[Mark]) -> Result<()> {
    ensure_font();
    let (w, h) = (img.width as u32, img.height as u32);
    let area = Canvas::with_buffer(&mut img.pixels, (w, h)).into_drawing_area();
    let fail = |e: DrawingAreaErrorKind<_>| Error::invalid(format!("drawing failed: {e:?}"));
    for m in marks {
        let colour = RGBColor(m.color[0], m.color[1], m.color[2]);
        let at = placement.to_px(m.x, m.y);
        // A dark rim under the colour keeps light rings visible on light terrain.
        area.draw(&Circle::new(at, m.radius as i32, BLACK.stroke_width(4)))
            .map_err(fail)?;
        area.draw(&Circle::new(at, m.radius as i32, colour.stroke_width(2)))
            .map_err(fail)?;
    }
    if !marks.is_empty() {
        let (x0, y0) = (placement.left as i32 + 6, placement.top as i32 + 6);
        let row = 18;
        let width = 28
            + 8 * marks
                .iter()
                .map(|m| m.label.chars().count())
                .max()
                .unwrap_or(0) as i32;
        area.draw(&Rectangle::new(
            [(x0, y0), (x0 + width, y0 + row * marks.len() as i32 + 6)],
            WHITE.mix(0.85).filled(),
        ))
        .map_err(fail)?;
        for (k, m) in marks.iter().enumerate() {
            let y = y0 + 12 + row * k as i32;
            let colour = RGBColor(m.color[0], m.color[1], m.color[2]);
            area.draw(&Circle::new((x0 + 11, y), 5, BLACK.stroke_width(3)))
                .map_err(fail)?;
            area.draw(&Circle::new((x0 + 11, y), 5, colour.stroke_width(2)))
                .map_err(fail)?;
            area.draw(&Text::new(
                m.label.clone(),
                (x0 + 22, y - 6),
                (FONT_FAMILY, 13).into_font().color(&BLACK),
            ))
            .map_err(fail)?;
        }
    }
    area.present().map_err(fail)?;
    Ok(())
}

/// Renders `raster` as a shaded relief map with colour bar and scale bar.
pub fn render_dem(raster: &Raster, opts: &RenderOptions) -> Result<RgbImage> {
    render_dem_placed(raster, opts).map(|(img, _)| img)
}

/// [`render_dem`], also saying where the map lies in the picture.
pub fn render_dem_placed(
    raster: &Raster,
    opts: &RenderOptions,
) -> Result<(RgbImage, MapPlacement)> {
    ensure_font();
    let stats = raster.stats();
    if stats.valid == 0 {
        return Err(Error::invalid("the raster has no valid cell to render"));
    }
    // Fit the map: shrink big rasters by area averaging, enlarge small ones by repetition.
    let longest = raster.width().max(raster.height());
    let shown = if longest > opts.max_size_px {
        let factor = longest as f64 / opts.max_size_px as f64;
        resample_area(raster, raster.resolution_m() * factor)?
    } else {
        raster.clone()
    };
    let shortest = shown.width().min(shown.height());
    let zoom = (opts.min_size_px / shortest.max(1))
        .max(1)
        .min(opts.max_size_px / shown.width().max(shown.height()).max(1))
        .max(1);
    let map_w = shown.width() * zoom;
    let map_h = shown.height() * zoom;
    let shade = hillshade(
        &shown,
        opts.sun_azimuth_deg,
        opts.sun_elevation_deg,
        opts.z_factor,
    )?;

    let (left, top, right, bottom) = (
        16usize,
        if opts.title.is_empty() { 16 } else { 40 },
        130usize,
        56usize,
    );
    let width = left + map_w + right;
    let height = top + map_h + bottom;
    let mut pixels = vec![255u8; width * height * 3];
    let range = (stats.max - stats.min).max(1e-9);
    for r in 0..map_h {
        for c in 0..map_w {
            let k = (r / zoom) * shown.width() + c / zoom;
            let v = shown.data()[k];
            let rgb = if v.is_nan() {
                [205, 205, 205]
            } else {
                let s = shade[k];
                shaded_colour(
                    (f64::from(v) - stats.min) / range,
                    if s.is_nan() { 1.0 } else { s },
                )
            };
            let o = ((top + r) * width + left + c) * 3;
            pixels[o..o + 3].copy_from_slice(&rgb);
        }
    }
    // Colour bar.
    let bar_x = left + map_w + 18;
    let bar_w = 22usize;
    let (bar_top, bar_bottom) = (top + 8, top + map_h.max(120) - 8);
    let bar_bottom = bar_bottom.min(height - 8);
    for y in bar_top..bar_bottom {
        let t = 1.0 - (y - bar_top) as f64 / (bar_bottom - bar_top - 1).max(1) as f64;
        let c = colorous::VIRIDIS.eval_continuous(t);
        for x in bar_x..bar_x + bar_w {
            let o = (y * width + x) * 3;
            pixels[o..o + 3].copy_from_slice(&[c.r, c.g, c.b]);
        }
    }
    {
        let area =
            Canvas::with_buffer(&mut pixels, (width as u32, height as u32)).into_drawing_area();
        let font = (FONT_FAMILY, 13).into_font();
        let draw_err =
            |e: DrawingAreaErrorKind<_>| Error::invalid(format!("drawing failed: {e:?}"));
        if !opts.title.is_empty() {
            area.draw(&Text::new(
                opts.title.clone(),
                (left as i32, 12),
                (FONT_FAMILY, 16).into_font(),
            ))
            .map_err(draw_err)?;
        }
        area.draw(&Rectangle::new(
            [
                (bar_x as i32, bar_top as i32),
                ((bar_x + bar_w) as i32, bar_bottom as i32),
            ],
            BLACK.stroke_width(1),
        ))
        .map_err(draw_err)?;
        let step = nice_step(range, 5);
        let mut v = (stats.min / step).ceil() * step;
        while v <= stats.max + 1e-9 {
            let t = (v - stats.min) / range;
            let y = bar_bottom as f64 - t * (bar_bottom - bar_top) as f64;
            let y = y.round() as i32;
            let x = (bar_x + bar_w) as i32;
            area.draw(&PathElement::new([(x, y), (x + 5, y)], BLACK))
                .map_err(draw_err)?;
            area.draw(&Text::new(
                format!("{} m", fmt_metres(v, step)),
                (x + 8, y - 7),
                font.clone(),
            ))
            .map_err(draw_err)?;
            v += step;
        }
        // Scale bar: a nice length near a quarter of the map width.
        let metres_per_px = shown.transform().pixel_width() / zoom as f64;
        let map_m = map_w as f64 * metres_per_px;
        let len_m = nice_step(map_m / 4.0, 1);
        let len_px = (len_m / metres_per_px).round() as i32;
        let (sx, sy) = (left as i32, (top + map_h + 20) as i32);
        area.draw(&Rectangle::new(
            [(sx, sy), (sx + len_px / 2, sy + 8)],
            BLACK.filled(),
        ))
        .map_err(draw_err)?;
        area.draw(&Rectangle::new(
            [(sx + len_px / 2, sy), (sx + len_px, sy + 8)],
            BLACK.stroke_width(1),
        ))
        .map_err(draw_err)?;
        area.draw(&Text::new(
            format!("{} m", fmt_metres(len_m, len_m)),
            (sx + len_px + 8, sy - 3),
            font.clone(),
        ))
        .map_err(draw_err)?;
        let res = raster.resolution_m();
        area.draw(&Text::new(
            format!(
                "{} x {} cells, {} m/cell",
                raster.width(),
                raster.height(),
                fmt_metres(res, nice_step(res, 1) / 10.0)
            ),
            (left as i32, sy + 16),
            font,
        ))
        .map_err(draw_err)?;
        area.present().map_err(draw_err)?;
    }
    let st = shown.transform();
    let placement = MapPlacement {
        left: left as f64,
        top: top as f64,
        origin_x: st.origin_x(),
        origin_y: st.origin_y(),
        px_per_m_x: zoom as f64 / st.pixel_width(),
        px_per_m_y: zoom as f64 / st.pixel_height(),
    };
    Ok((
        RgbImage {
            width,
            height,
            pixels,
        },
        placement,
    ))
}

/// One labelled picture in a grid of [`render_panels`].
#[derive(Debug, Clone)]
pub struct Panel {
    /// The raster to draw (its cell size sets the hillshade slopes).
    pub raster: Raster,
    /// Caption under the panel.
    pub caption: String,
    /// Colour range in metres; `None` uses the panel's own min and max.
    pub range: Option<(f64, f64)>,
}

/// Draws panels in a grid of `columns`, each scaled to `panel_px` pixels
/// across, with its caption below: for previews of local/global pairs.
pub fn render_panels(
    panels: &[Panel],
    columns: usize,
    panel_px: usize,
    title: &str,
) -> Result<RgbImage> {
    ensure_font();
    if panels.is_empty() || columns == 0 || panel_px < 8 {
        return Err(Error::invalid("nothing to draw"));
    }
    let rows = panels.len().div_ceil(columns);
    let (gap, caption_h, top) = (10usize, 22usize, if title.is_empty() { 8 } else { 34 });
    let width = gap + columns * (panel_px + gap);
    let height = top + rows * (panel_px + caption_h + gap);
    let mut pixels = vec![255u8; width * height * 3];
    for (k, p) in panels.iter().enumerate() {
        let (col, row) = (k % columns, k / columns);
        let (x0, y0) = (
            gap + col * (panel_px + gap),
            top + row * (panel_px + caption_h + gap),
        );
        let r = &p.raster;
        let s = r.stats();
        let (lo, hi) = p.range.unwrap_or((s.min, s.max));
        let span = if hi > lo { hi - lo } else { 1.0 };
        let shade = hillshade(r, 315.0, 45.0, 1.0)?;
        let scale = panel_px as f64 / r.width().max(r.height()) as f64;
        for py in 0..panel_px {
            for px in 0..panel_px {
                let (c, rr) = ((px as f64 / scale) as usize, (py as f64 / scale) as usize);
                if c >= r.width() || rr >= r.height() {
                    continue;
                }
                let v = r.get(c, rr);
                let sh = shade[rr * r.width() + c];
                let rgb = if v.is_nan() {
                    [205, 205, 205]
                } else {
                    shaded_colour(
                        (f64::from(v) - lo) / span,
                        if sh.is_nan() { 1.0 } else { sh },
                    )
                };
                let o = ((y0 + py) * width + x0 + px) * 3;
                pixels[o..o + 3].copy_from_slice(&rgb);
            }
        }
    }
    {
        let area =
            Canvas::with_buffer(&mut pixels, (width as u32, height as u32)).into_drawing_area();
        let draw_err =
            |e: DrawingAreaErrorKind<_>| Error::invalid(format!("drawing failed: {e:?}"));
        if !title.is_empty() {
            area.draw(&Text::new(
                title.to_string(),
                (gap as i32, 10),
                (FONT_FAMILY, 16).into_font(),
            ))
            .map_err(draw_err)?;
        }
        for (k, p) in panels.iter().enumerate() {
            let (col, row) = (k % columns, k / columns);
            let (x0, y0) = (
                gap + col * (panel_px + gap),
                top + row * (panel_px + caption_h + gap),
            );
            area.draw(&Text::new(
                p.caption.clone(),
                (x0 as i32, (y0 + panel_px + 4) as i32),
                (FONT_FAMILY, 12).into_font(),
            ))
            .map_err(draw_err)?;
        }
        area.present().map_err(draw_err)?;
    }
    Ok(RgbImage {
        width,
        height,
        pixels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::GeoTransform;

    #[test]
    fn a_mark_rings_its_world_position_and_is_listed() {
        let t = GeoTransform::new(100.0, 200.0, 1.0, 1.0).unwrap();
        let r = Raster::from_fn(60, 60, t, |c, r| (c + r) as f32 * 0.1).unwrap();
        let (mut img, place) = render_dem_placed(&r, &RenderOptions::default()).unwrap();
        let before = img.pixels.clone();
        let mark = Mark {
            x: 130.0,
            y: 170.0,
            radius: 10,
            color: [255, 0, 255],
            label: "fix".into(),
        };
        draw_marks(&mut img, &place, &[mark]).unwrap();
        let px = |x: i32, y: i32| {
            let at = (y as usize * img.width + x as usize) * 3;
            [img.pixels[at], img.pixels[at + 1], img.pixels[at + 2]]
        };
        let (cx, cy) = place.to_px(130.0, 170.0);
        // The ring passes 10 px east of the point, in the mark's colour;
        // the point itself is left as it was.
        assert!(
            (8..=12).any(|d| px(cx + d, cy) == [255, 0, 255]),
            "no ring east of the mark"
        );
        let at = (cy as usize * img.width + cx as usize) * 3;
        assert_eq!(&img.pixels[at..at + 3], &before[at..at + 3]);
    }

    #[test]
    fn flat_terrain_is_lit_by_the_sun_elevation() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        let r = Raster::filled(5, 5, 3.0, t).unwrap();
        let h = hillshade(&r, 315.0, 30.0, 1.0).unwrap();
        assert!((h[12] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn slopes_facing_the_sun_are_brighter() {
        let t = GeoTransform::with_resolution(1.0).unwrap();
        // Rising to the east: faces west, away from a sun in the east.
        let r = Raster::from_fn(7, 7, t, |c, _| c as f32).unwrap();
        let lit_from_west = hillshade(&r, 270.0, 45.0, 1.0).unwrap()[24];
        let lit_from_east = hillshade(&r, 90.0, 45.0, 1.0).unwrap()[24];
        assert!(lit_from_west > lit_from_east);
    }

    #[test]
    fn render_draws_map_and_bars() {
        let t = GeoTransform::with_resolution(2.0).unwrap();
        let mut r = Raster::from_fn(50, 40, t, |c, row| {
            ((c as f32) * 0.3).sin() * 4.0 + row as f32 * 0.1
        })
        .unwrap();
        r.set(0, 0, f32::NAN);
        let img = render_dem(
            &r,
            &RenderOptions {
                title: "test".into(),
                ..Default::default()
            },
        )
        .unwrap();
        assert!(img.width > 400 && img.height > 320);
        // The map area holds colour, the margin is white, the NaN cell grey.
        let px = |x: usize, y: usize| &img.pixels[(y * img.width + x) * 3..][..3];
        assert_eq!(px(2, 2), [255, 255, 255]);
        assert_eq!(px(17, 41), [205, 205, 205]);
        assert_ne!(px(200, 200), [255, 255, 255]);
        let png = img.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let all_nan = Raster::filled(3, 3, f32::NAN, t).unwrap();
        assert!(render_dem(&all_nan, &RenderOptions::default()).is_err());
    }

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(30.0, 5), 5.0);
        assert_eq!(nice_step(1870.0, 5), 500.0);
        assert_eq!(nice_step(0.8, 4), 0.2);
    }
}
