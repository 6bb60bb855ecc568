//! `report.png`: a bar chart of an evaluation's metrics, drawn with `plotters` into an RGB buffer. Text
//! is rasterised with `ab_glyph` from a font compiled into the binary (Hack, from
//! `epaint_default_fonts`), so nothing is read from the system or downloaded.

use std::path::Path;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use ambres::eval::EvalReport;
use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingBackend, DrawingErrorKind,
};

/// A bitmap backend whose text comes from an embedded TrueType font.
struct GlyphBackend<'a> {
    inner: BitMapBackend<'a>,
    font: FontRef<'static>,
}

type Kind<'a> = DrawingErrorKind<<BitMapBackend<'a> as DrawingBackend>::ErrorType>;

impl GlyphBackend<'_> {
    /// Glyph outlines of `text` at `size` px: positioned glyphs and the layout width, ascent, descent.
    fn layout(&self, text: &str, size: f64) -> (Vec<ab_glyph::Glyph>, f32, f32, f32) {
        let scaled = self.font.as_scaled(PxScale::from(size as f32));
        let mut x = 0.0f32;
        let mut glyphs = Vec::new();
        let mut last = None;
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            if let Some(prev) = last {
                x += scaled.kern(prev, id);
            }
            glyphs.push(id.with_scale_and_position(scaled.scale(), point(x, scaled.ascent())));
            x += scaled.h_advance(id);
            last = Some(id);
        }
        (glyphs, x, scaled.ascent(), scaled.descent())
    }
}

impl<'a> DrawingBackend for GlyphBackend<'a> {
    type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), Kind<'a>> {
        self.inner.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), Kind<'a>> {
        self.inner.present()
    }
    fn draw_pixel(&mut self, p: BackendCoord, c: BackendColor) -> Result<(), Kind<'a>> {
        self.inner.draw_pixel(p, c)
    }
    fn draw_line<S: BackendStyle>(
        &mut self,
        a: BackendCoord,
        b: BackendCoord,
        s: &S,
    ) -> Result<(), Kind<'a>> {
        self.inner.draw_line(a, b, s)
    }
    fn draw_rect<S: BackendStyle>(
        &mut self,
        a: BackendCoord,
        b: BackendCoord,
        s: &S,
        fill: bool,
    ) -> Result<(), Kind<'a>> {
        self.inner.draw_rect(a, b, s, fill)
    }
    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        s: &S,
    ) -> Result<(), Kind<'a>> {
        self.inner.fill_polygon(vert, s)
    }

    fn estimate_text_size<T: BackendTextStyle>(
        &self,
        text: &str,
        style: &T,
    ) -> Result<(u32, u32), Kind<'a>> {
        let (_, width, ascent, descent) = self.layout(text, style.size());
        let (w, h) = (width.ceil() as u32, (ascent - descent).ceil() as u32);
        Ok(match style.transform() {
            plotters_backend::FontTransform::Rotate90
            | plotters_backend::FontTransform::Rotate270 => (h, w),
            _ => (w, h),
        })
    }

    fn draw_text<T: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &T,
        pos: BackendCoord,
    ) -> Result<(), Kind<'a>> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let (glyphs, width, ascent, descent) = self.layout(text, style.size());
        let height = ascent - descent;
        let dx = match style.anchor().h_pos {
            HPos::Left => 0.0,
            HPos::Right => -width,
            HPos::Center => -width / 2.0,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0.0,
            VPos::Center => -height / 2.0,
            VPos::Bottom => -height,
        };
        let transform = style.transform();
        let (w, h) = self.get_size();
        let mut result = Ok(());
        for glyph in glyphs {
            let Some(outline) = self.font.outline_glyph(glyph) else {
                continue;
            };
            let bounds = outline.px_bounds();
            outline.draw(|gx, gy, coverage| {
                if coverage <= 0.0 || result.is_err() {
                    return;
                }
                let x = (bounds.min.x + gx as f32 + dx).round() as i32;
                let y = (bounds.min.y + gy as f32 + dy).round() as i32;
                let (x, y) = transform.transform(x, y);
                let (x, y) = (pos.0 + x, pos.1 + y);
                if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
                    let c = BackendColor {
                        alpha: color.alpha * f64::from(coverage.min(1.0)),
                        rgb: color.rgb,
                    };
                    result = self.inner.draw_pixel((x, y), c);
                }
            });
            result
                .as_ref()
                .map_err(|_| DrawingErrorKind::FontError("cannot draw text".into()))
                .map(|_| ())?;
        }
        Ok(())
    }
}

/// Draws the metrics of `report` as a PNG bar chart at `path`.
pub fn write_chart(report: &EvalReport, path: &Path) -> anyhow::Result<()> {
    let (width, height) = (900u32, 520u32);
    let mut buffer = vec![255u8; (width * height * 3) as usize];
    let m = &report.metrics;
    let bars: Vec<(&str, Option<f64>)> = vec![
        ("IoU", m.iou),
        ("precision", Some(m.precision)),
        ("recall", Some(m.recall)),
        ("F1", Some(m.f1)),
        ("resolution", m.resolution_success),
        ("point acc.", m.point_accuracy),
    ];
    {
        let font = FontRef::try_from_slice(epaint_default_fonts::HACK_REGULAR)
            .map_err(|e| anyhow::anyhow!("embedded font: {e}"))?;
        let backend = GlyphBackend {
            inner: BitMapBackend::with_buffer(&mut buffer, (width, height)),
            font,
        };
        let root = backend.into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let title = format!(
            "{} ({}) on {} — {} samples",
            report.run.backend, report.run.classifier, report.run.split, m.samples
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d((0..bars.len() - 1).into_segmented(), 0f64..1.1)
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let names: Vec<&str> = bars.iter().map(|(n, _)| *n).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .max_light_lines(1)
            .y_desc("score")
            .y_labels(12)
            .x_labels(bars.len())
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) => names.get(*i).map_or(String::new(), |n| n.to_string()),
                _ => String::new(),
            })
            .label_style(("sans-serif", 16))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let palette = [
            RGBColor(78, 121, 167),
            RGBColor(242, 142, 43),
            RGBColor(89, 169, 79),
            RGBColor(237, 201, 72),
            RGBColor(176, 122, 161),
            RGBColor(118, 183, 178),
        ];
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, v))| {
                let mut bar = Rectangle::new(
                    [
                        (SegmentValue::Exact(i), 0.0),
                        (SegmentValue::Exact(i + 1), v.unwrap_or(0.0)),
                    ],
                    palette[i % palette.len()].filled(),
                );
                bar.set_margin(0, 0, 18, 18);
                bar
            }))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, v))| {
                let label = v.map_or_else(|| "–".to_string(), |v| format!("{v:.2}"));
                Text::new(
                    label,
                    (SegmentValue::CenterOf(i), v.unwrap_or(0.0) + 0.02),
                    ("sans-serif", 18).into_font().color(&BLACK).pos(
                        plotters::style::text_anchor::Pos::new(HPos::Center, VPos::Bottom),
                    ),
                )
            }))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    let image = image::RgbImage::from_raw(width, height, buffer)
        .ok_or_else(|| anyhow::anyhow!("chart buffer has the wrong size"))?;
    image
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    Ok(())
}
