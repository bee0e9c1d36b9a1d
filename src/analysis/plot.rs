//! The pictures of `ewam probe`: the routing heatmap and the handoff curve,
//! drawn with `plotters` into an RGB buffer and encoded as PNG in memory (the
//! caller writes the bytes, so a failed run writes nothing).
//!
//! Text uses DejaVu Sans embedded in the binary (the `dejavu` crate through
//! plotters' `ab_glyph` backend), so the pictures come out the same on a
//! headless machine with no system fonts and no fontconfig.

use std::sync::Once;

use plotters::coord::ranged1d::SegmentValue;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontTransform;

use crate::analysis::routing::{Crossover, Stage};
use crate::models::ewam::call::Source;
use crate::{Error, Result};

const FONT: &str = "sans-serif";

/// Register the embedded font once per process.
fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
        let _ = plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold());
    });
}

fn plot_err(what: &str) -> impl Fn(String) -> Error + '_ {
    move |e| Error::Internal(format!("drawing {what}: {e}"))
}

/// Encode an RGB8 buffer as PNG.
pub fn encode_png(rgb: &[u8], (w, h): (u32, u32)) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let err = |e: png::EncodingError| Error::Internal(format!("PNG encoding: {e}"));
    let mut wr = enc.write_header().map_err(err)?;
    wr.write_image_data(rgb).map_err(err)?;
    wr.finish().map_err(err)?;
    Ok(out)
}

// ---- routing heatmap ----

const CELL_W: u32 = 104;
const GRID_LEFT: u32 = 112;
const GRID_TOP: u32 = 92;
const BOTTOM: u32 = 76;
const BAR_GAP: u32 = 34;
const BAR_W: u32 = 22;
const RIGHT: u32 = 78;

/// Row height of the heatmap for a model with `layers` blocks.
fn cell_h(layers: usize) -> u32 {
    (640 / layers.max(1) as u32).clamp(16, 44)
}

/// Pixel size of `routing.png` for a model with `layers` blocks.
pub fn routing_size(layers: usize) -> (u32, u32) {
    (
        GRID_LEFT + 5 * CELL_W + BAR_GAP + BAR_W + RIGHT,
        GRID_TOP + layers as u32 * cell_h(layers) + BOTTOM,
    )
}

/// Fill of a hidden cell (outside the colour scale).
const HIDDEN: RGBColor = RGBColor(205, 205, 205);

/// Viridis on an absolute 0-1 scale (values are clamped).
fn colour(v: f64) -> RGBColor {
    ViridisRGB::get_color(v.clamp(0.0, 1.0) as f32)
}

/// Black or white, whichever reads better on `c`.
fn ink(c: RGBColor) -> RGBColor {
    let l = 0.2126 * c.0 as f64 + 0.7152 * c.1 as f64 + 0.0722 * c.2 as f64;
    if l > 140.0 {
        BLACK
    } else {
        WHITE
    }
}

/// The heatmap of action-query allocation: one row per block (block 0 at
/// the top), one column per source, colour on an absolute 0-1 scale, the
/// value printed in each cell; cells of sources an intervention hides
/// (`hidden`, `[layers][5]`, may be empty) are grey and say so. `blocks` is
/// `[layers][5]`.
pub fn routing_png(
    blocks: &[[f64; 5]],
    hidden: &[[bool; 5]],
    title: &str,
    subtitle: &str,
) -> Result<Vec<u8>> {
    let (buf, size) = routing_rgb(blocks, hidden, title, subtitle, "action")?;
    encode_png(&buf, size)
}

/// Pixel size of `routing-queries.png` for a model with `layers` blocks:
/// two heatmaps side by side.
pub fn routing_pair_size(layers: usize) -> (u32, u32) {
    let (w, h) = routing_size(layers);
    (2 * w, h)
}

/// Two heatmaps side by side, each as [`routing_png`] draws it for the
/// query stream it names: `(queries, blocks, title)`, left then right (the
/// paper's mask-ablation figure: the VL queries beside the action queries).
pub fn routing_pair_png(
    left: (&str, &[[f64; 5]], &str),
    right: (&str, &[[f64; 5]], &str),
    subtitle: &str,
) -> Result<Vec<u8>> {
    let (a, (w, h)) = routing_rgb(left.1, &[], left.2, subtitle, left.0)?;
    let (b, size_b) = routing_rgb(right.1, &[], right.2, subtitle, right.0)?;
    if size_b != (w, h) {
        return Err(Error::Internal(format!(
            "routing panels of {w} x {h} and {} x {} pixels",
            size_b.0, size_b.1
        )));
    }
    let row = 3 * w as usize;
    let mut buf = Vec::with_capacity(2 * a.len());
    for (ra, rb) in a.chunks_exact(row).zip(b.chunks_exact(row)) {
        buf.extend_from_slice(ra);
        buf.extend_from_slice(rb);
    }
    encode_png(&buf, (2 * w, h))
}

/// The heatmap of one query stream's allocation as an RGB buffer and its
/// size (see [`routing_png`]); `queries` names the stream in the footer.
pub fn routing_rgb(
    blocks: &[[f64; 5]],
    hidden: &[[bool; 5]],
    title: &str,
    subtitle: &str,
    queries: &str,
) -> Result<(Vec<u8>, (u32, u32))> {
    fonts();
    let layers = blocks.len();
    let (w, h) = routing_size(layers);
    let ch = cell_h(layers) as i32;
    let cw = CELL_W as i32;
    let (gl, gt) = (GRID_LEFT as i32, GRID_TOP as i32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let e = plot_err("routing.png");
        let de = |x: DrawingAreaErrorKind<_>| e(x.to_string());
        root.fill(&WHITE).map_err(de)?;
        let centre = |size: u32| {
            TextStyle::from((FONT, size).into_font()).pos(Pos::new(HPos::Center, VPos::Center))
        };
        let mid_x = gl + 5 * cw / 2;
        root.draw_text(
            title,
            &TextStyle::from((FONT, 21).into_font().style(FontStyle::Bold))
                .pos(Pos::new(HPos::Center, VPos::Top)),
            (w as i32 / 2, 10),
        )
        .map_err(de)?;
        root.draw_text(
            subtitle,
            &TextStyle::from((FONT, 14).into_font()).pos(Pos::new(HPos::Center, VPos::Top)),
            (w as i32 / 2, 40),
        )
        .map_err(de)?;
        root.draw_text("key source", &centre(15), (mid_x, gt - 16))
            .map_err(de)?;
        let label = (ch - 6).clamp(11, 17) as u32;
        for (l, row) in blocks.iter().enumerate() {
            let y0 = gt + l as i32 * ch;
            for (s, &v) in row.iter().enumerate() {
                let x0 = gl + s as i32 * cw;
                let is_hidden = hidden.get(l).is_some_and(|h| h[s]);
                let c = if is_hidden { HIDDEN } else { colour(v) };
                root.draw(&Rectangle::new([(x0, y0), (x0 + cw, y0 + ch)], c.filled()))
                    .map_err(de)?;
                root.draw_text(
                    &if is_hidden {
                        "hidden".to_string()
                    } else {
                        format!("{v:.2}")
                    },
                    &centre(label).color(&ink(c)),
                    (x0 + cw / 2, y0 + ch / 2),
                )
                .map_err(de)?;
            }
            root.draw_text(
                &l.to_string(),
                &TextStyle::from((FONT, label.min(15)).into_font())
                    .pos(Pos::new(HPos::Right, VPos::Center)),
                (gl - 8, y0 + ch / 2),
            )
            .map_err(de)?;
        }
        let gb = gt + layers as i32 * ch;
        root.draw(&Rectangle::new(
            [(gl, gt), (gl + 5 * cw, gb)],
            BLACK.stroke_width(1),
        ))
        .map_err(de)?;
        for (s, src) in Source::ALL.iter().enumerate() {
            root.draw_text(
                src.name(),
                &TextStyle::from((FONT, 15).into_font()).pos(Pos::new(HPos::Center, VPos::Top)),
                (gl + s as i32 * cw + cw / 2, gb + 8),
            )
            .map_err(de)?;
        }
        root.draw_text(
            &format!("each row sums to 1 (share of the {queries} queries' attention)"),
            &TextStyle::from((FONT, 13).into_font()).pos(Pos::new(HPos::Center, VPos::Top)),
            (mid_x, gb + 34),
        )
        .map_err(de)?;
        root.draw_text(
            "block (depth increases downward)",
            &TextStyle::from((FONT, 15).into_font())
                .transform(FontTransform::Rotate270)
                .pos(Pos::new(HPos::Center, VPos::Center)),
            (28, (gt + gb) / 2),
        )
        .map_err(de)?;
        // Colour bar: 1 at the top, 0 at the bottom.
        let bx = gl + 5 * cw + BAR_GAP as i32;
        let bh = gb - gt;
        for y in 0..bh {
            let v = 1.0 - (y as f64 + 0.5) / bh as f64;
            root.draw(&Rectangle::new(
                [(bx, gt + y), (bx + BAR_W as i32, gt + y + 1)],
                colour(v).filled(),
            ))
            .map_err(de)?;
        }
        root.draw(&Rectangle::new(
            [(bx, gt), (bx + BAR_W as i32, gb)],
            BLACK.stroke_width(1),
        ))
        .map_err(de)?;
        for k in 0..=4 {
            let v = k as f64 / 4.0;
            let y = gb - (v * bh as f64).round() as i32;
            root.draw(&PathElement::new(
                vec![(bx + BAR_W as i32, y), (bx + BAR_W as i32 + 5, y)],
                BLACK,
            ))
            .map_err(de)?;
            root.draw_text(
                &format!("{v:.2}"),
                &TextStyle::from((FONT, 13).into_font()).pos(Pos::new(HPos::Left, VPos::Center)),
                (bx + BAR_W as i32 + 8, y),
            )
            .map_err(de)?;
        }
        root.draw_text(
            "R",
            &TextStyle::from((FONT, 15).into_font().style(FontStyle::Bold))
                .pos(Pos::new(HPos::Center, VPos::Bottom)),
            (bx + BAR_W as i32 / 2, gt - 6),
        )
        .map_err(de)?;
        root.present().map_err(de)?;
    }
    Ok((buf, (w, h)))
}

// ---- handoff curve ----

/// Pixel size of `handoff.png`.
pub const HANDOFF_SIZE: (u32, u32) = (1000, 540);

/// One curve of the handoff plot.
#[derive(Debug, Clone)]
pub struct Curve {
    pub label: String,
    /// Future minus vl_image allocation per block (fractions).
    pub diff: Vec<f64>,
    pub crossover: Option<Crossover>,
}

const CURVE_COLOURS: [RGBColor; 3] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
];

/// The y range in percentage points: symmetric, a multiple of 10 just above
/// the largest |difference| (at least 10, at most 100).
pub fn handoff_range(curves: &[Curve]) -> f64 {
    let m = curves
        .iter()
        .flat_map(|c| c.diff.iter())
        .fold(0.0f64, |m, d| m.max(d.abs() * 100.0));
    ((m * 1.1 / 10.0).ceil() * 10.0).clamp(10.0, 100.0)
}

/// The handoff curve(s): future-frame minus VL-image allocation per block in
/// percentage points, the stages shaded, each curve's crossover marked.
pub fn handoff_png(curves: &[Curve], stages: &[Stage], title: &str) -> Result<Vec<u8>> {
    fonts();
    let layers = curves.first().map_or(0, |c| c.diff.len());
    if layers == 0 {
        return Err(Error::Internal("handoff plot of no blocks".into()));
    }
    let (w, h) = HANDOFF_SIZE;
    let ymax = handoff_range(curves);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let e = plot_err("handoff.png");
        let de = |x: DrawingAreaErrorKind<_>| e(x.to_string());
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(de)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 21).into_font().style(FontStyle::Bold))
            .margin(18)
            .x_label_area_size(52)
            .y_label_area_size(76)
            // Segments 0..=layers-1: one per block, labels at their centres.
            .build_cartesian_2d((0..layers as i32 - 1).into_segmented(), -ymax..ymax)
            .map_err(de)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(RGBColor(238, 238, 238))
            .x_labels(layers.min(32))
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(l) => l.to_string(),
                _ => String::new(),
            })
            .y_label_formatter(&|v| {
                if v.abs() < 1e-9 {
                    "0".to_string()
                } else {
                    format!("{v:+.0}")
                }
            })
            .x_desc("block")
            .y_desc("future − VL-image allocation (percentage points)")
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 15))
            .draw()
            .map_err(de)?;
        // Stages: alternate shading, names along the top.
        for (i, st) in stages.iter().enumerate() {
            let (a, b) = (st.first as i32, st.last as i32 + 1);
            if i % 2 == 1 {
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [
                            (SegmentValue::Exact(a), -ymax),
                            (SegmentValue::Exact(b), ymax),
                        ],
                        RGBColor(228, 228, 228).mix(0.6).filled(),
                    )))
                    .map_err(de)?;
            }
            let name = st.name.split(' ').next().unwrap_or(&st.name).to_string();
            let (px, _) = chart.backend_coord(&(SegmentValue::Exact(a), ymax));
            let (qx, py) = chart.backend_coord(&(SegmentValue::Exact(b), ymax));
            root.draw_text(
                &name,
                &TextStyle::from((FONT, 14).into_font())
                    .color(&RGBColor(110, 110, 110))
                    .pos(Pos::new(HPos::Center, VPos::Top)),
                ((px + qx) / 2, py + 4),
            )
            .map_err(de)?;
        }
        let xs = |l: usize| SegmentValue::CenterOf(l as i32);
        chart
            .draw_series(LineSeries::new(
                [(SegmentValue::Exact(0), 0.0), (SegmentValue::Last, 0.0)],
                BLACK.mix(0.5),
            ))
            .map_err(de)?;
        let (_, zero_y) = chart.backend_coord(&(SegmentValue::Exact(0), 0.0));
        let (right_x, _) = chart.backend_coord(&(SegmentValue::Last, 0.0));
        let note = TextStyle::from((FONT, 13).into_font())
            .color(&RGBColor(90, 90, 90))
            .pos(Pos::new(HPos::Right, VPos::Top));
        root.draw_text("future > image", &note, (right_x - 6, zero_y - 18))
            .map_err(de)?;
        root.draw_text("image > future", &note, (right_x - 6, zero_y + 5))
            .map_err(de)?;
        for (i, c) in curves.iter().enumerate() {
            let col = CURVE_COLOURS[i % CURVE_COLOURS.len()];
            chart
                .draw_series(LineSeries::new(
                    c.diff.iter().enumerate().map(|(l, &d)| (xs(l), 100.0 * d)),
                    col.stroke_width(2),
                ))
                .map_err(de)?
                .label(c.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], col.stroke_width(2))
                });
            chart
                .draw_series(
                    c.diff
                        .iter()
                        .enumerate()
                        .map(|(l, &d)| Circle::new((xs(l), 100.0 * d), 3, col.filled())),
                )
                .map_err(de)?;
            if let Some(x) = c.crossover {
                chart
                    .draw_series(DashedLineSeries::new(
                        [(xs(x.block), -ymax), (xs(x.block), ymax)],
                        6,
                        4,
                        col.stroke_width(2),
                    ))
                    .map_err(de)?
                    .label(format!(
                        "{}: crossover at block {} (future > image in {:.0}% of blocks {}-{})",
                        c.label,
                        x.block,
                        100.0 * x.persistence,
                        x.block,
                        layers - 1
                    ))
                    .legend(move |(x, y)| {
                        DashedPathElement::new(vec![(x, y), (x + 22, y)], 5, 3, col.stroke_width(2))
                    });
            } else {
                chart
                    .draw_series(std::iter::empty::<Circle<(SegmentValue<i32>, f64), i32>>())
                    .map_err(de)?
                    .label(format!("{}: no stable crossover", c.label))
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], WHITE));
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FONT, 13))
            .draw()
            .map_err(de)?;
        root.present().map_err(de)?;
    }
    encode_png(&buf, (w, h))
}
