//! The drawing surface of every picture: plotters' RGB bitmap backend with
//! text laid out by glyph, so labels read "0.612" and not "0. 612".
//!
//! plotters' own `ab_glyph` text path draws each glyph's outline at the
//! start of its advance, dropping the glyph's left side bearing. In a
//! monospace font that moves every narrow glyph (`.`, `-`, `1`, `:`) to
//! the left of its cell and leaves a gap after it. [`Canvas`] forwards
//! every drawing call to the bitmap backend but its own
//! [`DrawingBackend::draw_text`], which places each outline at its pixel
//! bounds as `ab_glyph` computes them (advance, bearing and kerning). The
//! layout box, anchors and rotations stay plotters', so every chart keeps
//! its geometry. Written here because neither crate offers the fix as an
//! option and the picture code should not fork plotters.

use crate::render::FONT;
use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use plotters::prelude::*;
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind,
};
use std::sync::OnceLock;

/// The embedded font, parsed once.
fn font() -> &'static FontRef<'static> {
    static PARSED: OnceLock<FontRef<'static>> = OnceLock::new();
    // The font is compiled in; the tests draw text, so a corrupt file in
    // the repository fails them rather than a user's run.
    PARSED.get_or_init(|| FontRef::try_from_slice(FONT).expect("the embedded font parses"))
}

/// An RGB bitmap in memory that draws text with correct glyph spacing.
pub struct Canvas<'a> {
    inner: BitMapBackend<'a>,
}

impl<'a> Canvas<'a> {
    /// A canvas over `buf`, an RGB buffer of `size.0 * size.1` pixels.
    pub fn with_buffer(buf: &'a mut [u8], size: (u32, u32)) -> Self {
        Self {
            inner: BitMapBackend::with_buffer(buf, size),
        }
    }
}

type Failure = DrawingErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

impl DrawingBackend for Canvas<'_> {
    type ErrorType = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }

    fn ensure_prepared(&mut self) -> Result<(), Failure> {
        self.inner.ensure_prepared()
    }

    fn present(&mut self) -> Result<(), Failure> {
        self.inner.present()
    }

    fn draw_pixel(&mut self, point: BackendCoord, color: BackendColor) -> Result<(), Failure> {
        self.inner.draw_pixel(point, color)
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), Failure> {
        self.inner.draw_line(from, to, style)
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), Failure> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), Failure> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn draw_text<S: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> Result<(), Failure> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        // plotters' box for the text (its advance widths), so anchors and
        // the space charts leave for labels are unchanged.
        let ((x0, y0), (x1, y1)) = style
            .layout_box(text)
            .map_err(|e| DrawingErrorKind::FontError(Box::new(e)))?;
        let (width, height) = (x1 - x0, y1 - y0);
        let dx = match style.anchor().h_pos {
            HPos::Left => 0,
            HPos::Center => -width / 2,
            HPos::Right => -width,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0,
            VPos::Center => -height / 2,
            VPos::Bottom => -height,
        };
        let transform = style.transform();
        let size = style.size() as f32;
        let scaled = font().as_scaled(PxScale::from(size));
        // The baseline sits half the size below the box's top, as in plotters.
        let baseline = size / 2.0;
        let (w, h) = self.get_size();
        let mut caret = 0.0f32;
        let mut previous = None;
        let mut pixels = Vec::new();
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            if let Some(p) = previous {
                caret += scaled.kern(p, id);
            }
            previous = Some(id);
            let glyph = id.with_scale_and_position(size, point(caret, baseline));
            caret += scaled.h_advance(id);
            let Some(outline) = font().outline_glyph(glyph) else {
                continue; // a space
            };
            let bounds = outline.px_bounds();
            outline.draw(|gx, gy, coverage| {
                pixels.push((
                    bounds.min.x as i32 + gx as i32,
                    bounds.min.y as i32 + gy as i32,
                    coverage,
                ))
            });
        }
        for (x, y, coverage) in pixels {
            let (x, y) = transform.transform(x + dx - x0, y + dy - y0);
            let (x, y) = (pos.0 + x, pos.1 + y);
            if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
                self.inner.draw_pixel(
                    (x, y),
                    BackendColor {
                        alpha: color.alpha * f64::from(coverage.clamp(0.0, 1.0)),
                        rgb: color.rgb,
                    },
                )?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{FONT_FAMILY, ensure_font};

    /// Columns of a rendered line of text that hold ink.
    fn inked_columns(text: &str) -> Vec<bool> {
        ensure_font();
        let (w, h) = (200u32, 40u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let area = Canvas::with_buffer(&mut buf, (w, h)).into_drawing_area();
            area.draw(&Text::new(
                text.to_string(),
                (10, 10),
                (FONT_FAMILY, 20).into_font().color(&BLACK),
            ))
            .unwrap();
            area.present().unwrap();
        }
        (0..w as usize)
            .map(|x| (0..h as usize).any(|y| buf[(y * w as usize + x) * 3] < 128))
            .collect()
    }

    /// The blank runs between inked runs, in pixels.
    fn gaps(cols: &[bool]) -> Vec<usize> {
        let first = cols.iter().position(|&c| c).unwrap();
        let last = cols.iter().rposition(|&c| c).unwrap();
        let mut gaps = Vec::new();
        let mut run = 0;
        for &c in &cols[first..=last] {
            if c {
                if run > 0 {
                    gaps.push(run);
                }
                run = 0;
            } else {
                run += 1;
            }
        }
        gaps
    }

    #[test]
    fn a_decimal_point_sits_between_its_digits() {
        // DejaVu Sans Mono centres the point in its cell, so the blanks
        // before and after it are equal. plotters' own text path drew it
        // at the cell's left: about 3 px before it and 9 px after.
        let g = gaps(&inked_columns("0.6"));
        assert_eq!(g.len(), 2, "three glyphs, two gaps: {g:?}");
        assert!(
            g[0].abs_diff(g[1]) <= 2,
            "blank before and after '.': {g:?}"
        );
        let g = gaps(&inked_columns("1-2"));
        assert_eq!(g.len(), 2, "{g:?}");
        assert!(
            g[0].abs_diff(g[1]) <= 2,
            "blank before and after '-': {g:?}"
        );
    }
}
