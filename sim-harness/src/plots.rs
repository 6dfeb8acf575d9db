//! Hand-written SVG plots for the evaluation report: Pareto front, box plots, Δ_F fit and training curves.
//!
//! Every function takes plain inputs and returns a complete, standalone SVG document as a `String`. Nothing here
//! panics on any input: non-finite values are skipped, empty inputs give a plot that says "no data", and every piece
//! of caller text is XML-escaped (characters XML 1.0 cannot carry are dropped).

use std::fmt::Write as _;

/// Canvas width in SVG user units.
const W: f64 = 720.0;
/// Canvas height in SVG user units.
const H: f64 = 480.0;
/// Approximate width of one character of sans-serif text, as a fraction of the font size.
const CHAR_W: f64 = 0.6;

/// Okabe–Ito colour-blind-safe palette (yellow last: it is weak on white).
const PALETTE: [&str; 7] = ["#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442"];
/// Colour of dominated Pareto points.
const GREY: &str = "#BBBBBB";
/// Colour of axes, text and baselines.
const INK: &str = "#222222";

/// The palette colour for a cluster / colour key (the same key gives the same colour in every plot).
pub fn palette_colour(key: usize) -> &'static str {
    PALETTE[key % PALETTE.len()]
}

/// One evaluated policy in objective space.
#[derive(Debug, Clone, PartialEq)]
pub struct ParetoPoint {
    /// First objective (horizontal axis).
    pub x: f64,
    /// Second objective (vertical axis).
    pub y: f64,
    /// Preference weight ω the policy was evaluated at; shown next to front points.
    pub omega: f64,
    /// K-means group of a front point (index into `cluster_names`); `None` for no group.
    pub cluster: Option<usize>,
    /// Whether the point is Pareto-efficient (dominated points are drawn light grey).
    pub on_front: bool,
}

/// A labelled reference point (a baseline controller) in objective space.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelledPoint {
    /// Horizontal coordinate.
    pub x: f64,
    /// Vertical coordinate.
    pub y: f64,
    /// Text shown next to the marker and in the legend.
    pub label: String,
}

/// One box of a box plot.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxGroup {
    /// Category label under the box.
    pub label: String,
    /// Samples (non-finite ones are ignored).
    pub values: Vec<f64>,
    /// Colour key (same palette as the Pareto clusters); `None` for a neutral colour.
    pub colour_key: Option<usize>,
}

/// One line with a shaded band (e.g. a training curve's mean and 95 % interval over seeds).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Horizontal coordinates.
    pub xs: Vec<f64>,
    /// Line values, one per `xs`.
    pub mean: Vec<f64>,
    /// Lower band edge, one per `xs` (may be empty: no band).
    pub lo: Vec<f64>,
    /// Upper band edge, one per `xs` (may be empty: no band).
    pub hi: Vec<f64>,
}

/// How the Pareto front's step line goes from one front point to the next (points sorted by x).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOrder {
    /// Vertical first, then horizontal: the attainment boundary when x is maximised and y minimised (or both
    /// maximised), e.g. x = efficiency, y = emissions as in the paper's Pareto figure.
    VerticalFirst,
    /// Horizontal first, then vertical: the attainment boundary when x is minimised (y either way).
    HorizontalFirst,
}

/// Writes an SVG document to `path` atomically (temporary file + rename).
pub fn write_svg(path: &std::path::Path, svg: &str) -> std::io::Result<()> {
    rsu_runtime::onnx::write_atomically(path, svg.as_bytes())
}

// ---------------------------------------------------------------------------------------------------------------
// Text and numbers
// ---------------------------------------------------------------------------------------------------------------

use crate::xml::escape as esc;

/// Shortens `s` to at most `max` characters, ending in "…" when cut.
fn truncate(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(max.saturating_sub(1)).collect();
        t.push('…');
        t
    }
}

/// Approximate rendered width of `s` at font size `size`.
fn text_w(s: &str, size: f64) -> f64 {
    s.chars().count() as f64 * size * CHAR_W
}

/// Formats a tick value given the tick step, so neighbouring ticks get distinct, short labels.
fn fmt_tick(v: f64, step: f64) -> String {
    if !v.is_finite() {
        return String::new();
    }
    let v = if step.is_finite() && step > 0.0 && v.abs() < step * 1e-9 { 0.0 } else { v };
    if v == 0.0 {
        return "0".to_string();
    }
    let step_mag = if step.is_finite() && step > 0.0 { step.log10().floor() } else { v.abs().log10().floor() };
    let a = v.abs();
    if !(1e-3..1e6).contains(&a) || step_mag < -4.0 {
        let prec = (a.log10().floor() - step_mag).clamp(0.0, 15.0) as usize;
        format!("{v:.prec$e}")
    } else {
        let decimals = (-step_mag).clamp(0.0, 12.0) as usize;
        format!("{v:.decimals$}")
    }
}

/// Formats a value with about three significant digits (for legends and annotations).
fn fmt_sig(v: f64) -> String {
    if !v.is_finite() {
        return "n/a".to_string();
    }
    if v == 0.0 {
        return "0".to_string();
    }
    let a = v.abs();
    if !(1e-3..1e6).contains(&a) {
        format!("{v:.2e}")
    } else {
        let decimals = (2.0 - a.log10().floor()).clamp(0.0, 5.0) as usize;
        let s = format!("{v:.decimals$}");
        if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Axes
// ---------------------------------------------------------------------------------------------------------------

/// A numeric axis: its shown range and ticks.
#[derive(Debug, Clone)]
struct Axis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
    labels: Vec<String>,
}

impl Axis {
    /// An axis covering the finite values of `values` (slightly padded) with nice ticks; `None` when none is
    /// finite.
    fn from_values(values: impl IntoIterator<Item = f64>) -> Option<Axis> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values.into_iter().filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if lo > hi {
            return None;
        }
        if lo == hi {
            let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
            lo -= d;
            hi += d;
        } else {
            // A small pad so markers on the extremes are not cut by the frame.
            let pad = (hi / 2.0 - lo / 2.0) * 0.08;
            lo -= pad;
            hi += pad;
        }
        let lo = if lo.is_finite() { lo } else { f64::MIN };
        let hi = if hi.is_finite() { hi } else { f64::MAX };
        Some(Axis::nice(lo, hi, 6.0))
    }

    /// Nice (1-2-5) ticks inside `[lo, hi]` (finite, `lo < hi`), about `target` of them.
    fn nice(lo: f64, hi: f64, target: f64) -> Axis {
        let half_span = hi / 2.0 - lo / 2.0;
        let raw = half_span * (2.0 / target);
        let fallback = |lo: f64, hi: f64| {
            let step = hi / 2.0 - lo / 2.0;
            Axis { lo, hi, ticks: vec![lo, hi], labels: vec![fmt_tick(lo, step), fmt_tick(hi, step)] }
        };
        if !(raw.is_finite() && raw > 0.0) {
            return fallback(lo, hi);
        }
        let mag = 10f64.powf(raw.log10().floor());
        let norm = raw / mag;
        let nice = if norm <= 1.0 {
            1.0
        } else if norm <= 2.0 {
            2.0
        } else if norm <= 5.0 {
            5.0
        } else {
            10.0
        };
        let step = nice * mag;
        if !(step.is_finite() && step > 0.0) {
            return fallback(lo, hi);
        }
        let n0 = (lo / step).ceil();
        let n1 = (hi / step).floor();
        if !(n0.is_finite() && n1.is_finite()) || n1 - n0 > 40.0 || n1 - n0 < 1.0 {
            return fallback(lo, hi);
        }
        let mut ticks = Vec::new();
        let mut i = n0;
        while i <= n1 {
            let t = i * step;
            if t.is_finite() && t >= lo && t <= hi {
                ticks.push(t);
            }
            i += 1.0;
        }
        if ticks.len() < 2 {
            return fallback(lo, hi);
        }
        let labels = ticks.iter().map(|&t| fmt_tick(t, step)).collect();
        Axis { lo, hi, ticks, labels }
    }

    /// Maps `v` to the pixel range `p0..p1` (overflow-safe for huge ranges).
    fn map(&self, v: f64, p0: f64, p1: f64) -> f64 {
        let span = self.hi / 2.0 - self.lo / 2.0;
        let t = if span > 0.0 { (v / 2.0 - self.lo / 2.0) / span } else { 0.5 };
        p0 + (p1 - p0) * t
    }

    fn max_label_w(&self, size: f64) -> f64 {
        self.labels.iter().map(|l| text_w(l, size)).fold(0.0, f64::max)
    }
}

/// The plotting rectangle in pixels.
#[derive(Debug, Clone, Copy)]
struct Area {
    l: f64,
    r: f64,
    t: f64,
    b: f64,
}

impl Area {
    fn px(&self, ax: &Axis, v: f64) -> f64 {
        ax.map(v, self.l, self.r)
    }
    fn py(&self, ax: &Axis, v: f64) -> f64 {
        ax.map(v, self.b, self.t)
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Legend
// ---------------------------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
enum Swatch {
    Dot(&'static str),
    Marker(usize),
    Line {
        colour: &'static str,
        dash: Option<&'static str>,
    },
    /// A thin translucent line (one of many runs).
    FaintLine(&'static str),
    Band(&'static str),
    LineBand(&'static str),
    Text,
}

#[derive(Debug, Clone)]
struct Entry {
    label: String,
    swatch: Swatch,
}

const LEGEND_FONT: f64 = 12.0;
const LEGEND_MAX_CHARS: usize = 26;

fn legend_width(entries: &[Entry]) -> f64 {
    if entries.is_empty() {
        return 0.0;
    }
    let w = entries.iter().map(|e| text_w(&truncate(&e.label, LEGEND_MAX_CHARS), LEGEND_FONT)).fold(0.0, f64::max);
    (w + 40.0).clamp(90.0, 240.0)
}

fn draw_legend(out: &mut String, x: f64, y: f64, entries: &[Entry]) {
    if entries.is_empty() {
        return;
    }
    let w = legend_width(entries);
    let h = entries.len() as f64 * 18.0 + 8.0;
    let _ = write!(
        out,
        r##"<g class="legend"><rect x="{x:.1}" y="{y:.1}" width="{w:.1}" height="{h:.1}" fill="#FFFFFF" stroke="#CCCCCC"/>"##
    );
    for (i, e) in entries.iter().enumerate() {
        let cy = y + 13.0 + i as f64 * 18.0;
        let sx = x + 14.0;
        match &e.swatch {
            Swatch::Dot(c) => {
                let _ = write!(out, r#"<circle class="legend-swatch" cx="{sx:.1}" cy="{cy:.1}" r="4.5" fill="{c}"/>"#);
            }
            Swatch::Marker(k) => out.push_str(&marker(*k, sx, cy, 6.0, "legend-swatch", "")),
            Swatch::Line { colour, dash } => {
                let d = dash.map(|d| format!(r#" stroke-dasharray="{d}""#)).unwrap_or_default();
                let _ = write!(
                    out,
                    r#"<line class="legend-swatch" x1="{:.1}" y1="{cy:.1}" x2="{:.1}" y2="{cy:.1}" stroke="{colour}" stroke-width="2"{d}/>"#,
                    sx - 9.0,
                    sx + 9.0
                );
            }
            Swatch::FaintLine(c) => {
                let _ = write!(
                    out,
                    r#"<line class="legend-swatch" x1="{:.1}" y1="{cy:.1}" x2="{:.1}" y2="{cy:.1}" stroke="{c}" stroke-width="1.2" stroke-opacity="0.35"/>"#,
                    sx - 9.0,
                    sx + 9.0
                );
            }
            Swatch::Band(c) | Swatch::LineBand(c) => {
                let _ = write!(
                    out,
                    r#"<rect class="legend-swatch" x="{:.1}" y="{:.1}" width="18" height="10" fill="{c}" fill-opacity="0.25"/>"#,
                    sx - 9.0,
                    cy - 5.0
                );
                if matches!(e.swatch, Swatch::LineBand(_)) {
                    let _ = write!(
                        out,
                        r#"<line x1="{:.1}" y1="{cy:.1}" x2="{:.1}" y2="{cy:.1}" stroke="{c}" stroke-width="2"/>"#,
                        sx - 9.0,
                        sx + 9.0
                    );
                }
            }
            Swatch::Text => {}
        }
        let tx = if matches!(e.swatch, Swatch::Text) { x + 6.0 } else { x + 28.0 };
        let style = if matches!(e.swatch, Swatch::Text) { r##" font-style="italic" fill="#555555""## } else { "" };
        let _ = write!(
            out,
            r#"<text x="{tx:.1}" y="{:.1}" font-size="{LEGEND_FONT}"{style}>{}</text>"#,
            cy + 4.0,
            esc(&truncate(&e.label, LEGEND_MAX_CHARS))
        );
    }
    out.push_str("</g>");
}

/// A baseline marker shape `k` (square, diamond, triangles, cross, star…) centred on (cx, cy).
fn marker(k: usize, cx: f64, cy: f64, r: f64, class: &str, extra: &str) -> String {
    let fill = INK;
    let pts: Vec<(f64, f64)> = match k % 6 {
        0 => vec![(-0.8, -0.8), (0.8, -0.8), (0.8, 0.8), (-0.8, 0.8)],
        1 => vec![(0.0, -1.1), (1.0, 0.0), (0.0, 1.1), (-1.0, 0.0)],
        2 => vec![(0.0, -1.0), (1.0, 0.8), (-1.0, 0.8)],
        3 => vec![(0.0, 1.0), (1.0, -0.8), (-1.0, -0.8)],
        4 => {
            // A plus-shaped cross.
            let a = 0.35;
            vec![
                (-a, -1.0),
                (a, -1.0),
                (a, -a),
                (1.0, -a),
                (1.0, a),
                (a, a),
                (a, 1.0),
                (-a, 1.0),
                (-a, a),
                (-1.0, a),
                (-1.0, -a),
                (-a, -a),
            ]
        }
        _ => (0..10)
            .map(|i| {
                let ang = std::f64::consts::PI * (i as f64) / 5.0 - std::f64::consts::FRAC_PI_2;
                let rr = if i % 2 == 0 { 1.2 } else { 0.5 };
                (rr * ang.cos(), rr * ang.sin())
            })
            .collect(),
    };
    let mut d = String::new();
    for (i, (px, py)) in pts.iter().enumerate() {
        let _ = write!(d, "{}{:.1},{:.1} ", if i == 0 { "M" } else { "L" }, cx + px * r, cy + py * r);
    }
    d.push('Z');
    format!(r##"<path class="{class}" d="{d}" fill="{fill}" stroke="#FFFFFF" stroke-width="0.8"{extra}/>"##)
}

// ---------------------------------------------------------------------------------------------------------------
// Canvas pieces
// ---------------------------------------------------------------------------------------------------------------

fn begin(title: &str) -> String {
    let mut out = String::with_capacity(16 * 1024);
    let _ = write!(
        out,
        r##"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {W} {H}" width="{W}" height="{H}" font-family="DejaVu Sans, Helvetica, Arial, sans-serif" fill="{INK}"><rect width="{W}" height="{H}" fill="#FFFFFF"/>"##
    );
    let size = (16.0f64).min((W - 40.0) / (title.chars().count().max(1) as f64 * CHAR_W)).max(9.0);
    let title = truncate(title, ((W - 40.0) / (9.0 * CHAR_W)) as usize);
    let _ = write!(
        out,
        r#"<text class="title" x="{:.1}" y="26" font-size="{size:.1}" font-weight="bold" text-anchor="middle">{}</text>"#,
        W / 2.0,
        esc(&title)
    );
    out
}

fn finish(mut out: String) -> String {
    out.push_str("</svg>\n");
    out
}

fn no_data(title: &str) -> String {
    let mut out = begin(title);
    let _ = write!(
        out,
        r##"<rect x="60" y="50" width="{:.1}" height="{:.1}" fill="none" stroke="#CCCCCC"/><text class="no-data" x="{:.1}" y="{:.1}" font-size="18" fill="#888888" text-anchor="middle">no data</text>"##,
        W - 80.0,
        H - 110.0,
        W / 2.0,
        H / 2.0
    );
    finish(out)
}

/// Lays the plot rectangle out from the y tick label width, the legend width and the room under the x axis.
fn layout(y_axis: &Axis, legend: &[Entry], bottom: f64) -> Area {
    let l = (y_axis.max_label_w(11.0) + 44.0).clamp(60.0, 200.0);
    let lw = legend_width(legend);
    let r = if lw > 0.0 { W - lw - 22.0 } else { W - 24.0 };
    Area { l, r, t: 44.0, b: H - bottom }
}

fn clip_def(out: &mut String, a: &Area) {
    let _ = write!(
        out,
        r#"<defs><clipPath id="plot-area"><rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}"/></clipPath></defs>"#,
        a.l,
        a.t,
        a.r - a.l,
        a.b - a.t
    );
}

fn draw_y_axis(out: &mut String, a: &Area, ax: &Axis, label: &str) {
    out.push_str(r#"<g class="y-axis">"#);
    for (t, l) in ax.ticks.iter().zip(&ax.labels) {
        let y = a.py(ax, *t);
        let _ = write!(
            out,
            r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#EEEEEE"/><line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{INK}"/><text x="{:.1}" y="{:.1}" font-size="11" text-anchor="end">{}</text>"##,
            a.l,
            a.r,
            a.l - 5.0,
            a.l,
            a.l - 8.0,
            y + 4.0,
            esc(l)
        );
    }
    let cy = (a.t + a.b) / 2.0;
    let x = (a.l - ax.max_label_w(11.0) - 22.0).max(14.0);
    let max_chars = ((a.b - a.t) / (13.0 * CHAR_W)) as usize;
    let _ = write!(
        out,
        r#"<text class="axis-label" x="{x:.1}" y="{cy:.1}" font-size="13" text-anchor="middle" transform="rotate(-90 {x:.1} {cy:.1})">{}</text></g>"#,
        esc(&truncate(label, max_chars))
    );
}

fn draw_x_axis(out: &mut String, a: &Area, ax: &Axis, label: &str) {
    out.push_str(r#"<g class="x-axis">"#);
    // Thin the tick labels when they would collide.
    let slot = (a.r - a.l) / (ax.ticks.len().max(1) as f64);
    let widest = ax.max_label_w(11.0) + 6.0;
    let every = if slot > 0.0 { (widest / slot).ceil().max(1.0) as usize } else { 1 };
    for (i, (t, l)) in ax.ticks.iter().zip(&ax.labels).enumerate() {
        let x = a.px(ax, *t);
        let _ = write!(
            out,
            r##"<line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="#EEEEEE"/><line x1="{x:.1}" y1="{:.1}" x2="{x:.1}" y2="{:.1}" stroke="{INK}"/>"##,
            a.t,
            a.b,
            a.b,
            a.b + 5.0
        );
        if i % every == 0 {
            let _ = write!(
                out,
                r#"<text x="{x:.1}" y="{:.1}" font-size="11" text-anchor="middle">{}</text>"#,
                a.b + 18.0,
                esc(l)
            );
        }
    }
    let max_chars = ((a.r - a.l) / (13.0 * CHAR_W)) as usize;
    let _ = write!(
        out,
        r#"<text class="axis-label" x="{:.1}" y="{:.1}" font-size="13" text-anchor="middle">{}</text></g>"#,
        (a.l + a.r) / 2.0,
        a.b + 40.0,
        esc(&truncate(label, max_chars))
    );
}

/// Title, clip rectangle and y axis: what every plot kind starts with.
fn canvas(title: &str, area: &Area, ya: &Axis, y_label: &str) -> String {
    let mut out = begin(title);
    clip_def(&mut out, area);
    draw_y_axis(&mut out, area, ya, y_label);
    out
}

/// [`canvas`] with the x axis too, and the clipped group the data goes in (closed by [`finish_xy`]).
fn xy_canvas(title: &str, area: &Area, (xa, ya): (&Axis, &Axis), (x_label, y_label): (&str, &str)) -> String {
    let mut out = canvas(title, area, ya, y_label);
    draw_x_axis(&mut out, area, xa, x_label);
    out.push_str(r#"<g clip-path="url(#plot-area)">"#);
    out
}

/// Frame and legend on top of the data, and the document's end.
fn finish_plot(mut out: String, area: &Area, legend: &[Entry]) -> String {
    draw_frame(&mut out, area);
    draw_legend(&mut out, area.r + 12.0, area.t, legend);
    finish(out)
}

/// Closes [`xy_canvas`]'s clipped group, then [`finish_plot`].
fn finish_xy(mut out: String, area: &Area, legend: &[Entry]) -> String {
    out.push_str("</g>");
    finish_plot(out, area, legend)
}

fn draw_frame(out: &mut String, a: &Area) {
    let _ = write!(
        out,
        r#"<rect class="frame" x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="{INK}"/>"#,
        a.l,
        a.t,
        a.r - a.l,
        a.b - a.t
    );
}

/// Places small annotation labels without overlapping each other or leaving the plot area.
struct LabelPlacer {
    boxes: Vec<(f64, f64, f64, f64)>,
    area: Area,
}

impl LabelPlacer {
    fn new(area: Area) -> Self {
        LabelPlacer { boxes: Vec::new(), area }
    }

    /// Reserves a box (e.g. a marker) so labels avoid it.
    fn reserve(&mut self, x0: f64, y0: f64, x1: f64, y1: f64) {
        self.boxes.push((x0, y0, x1, y1));
    }

    /// Returns (x, y, anchor) for text of width `w` near (px, py), or `None` if every candidate spot collides.
    fn place(&mut self, px: f64, py: f64, w: f64, size: f64) -> Option<(f64, f64, &'static str)> {
        let h = size + 1.0;
        let cands: [(f64, f64, &'static str); 8] = [
            (px + 6.0, py - 5.0, "start"),
            (px - 6.0, py - 5.0, "end"),
            (px + 6.0, py + h + 2.0, "start"),
            (px - 6.0, py + h + 2.0, "end"),
            (px, py - 8.0, "middle"),
            (px, py + h + 6.0, "middle"),
            (px + 8.0, py + h / 2.0 - 1.0, "start"),
            (px - 8.0, py + h / 2.0 - 1.0, "end"),
        ];
        for (x, y, anchor) in cands {
            let x0 = match anchor {
                "start" => x,
                "end" => x - w,
                _ => x - w / 2.0,
            };
            let b = (x0, y - h + 2.0, x0 + w, y + 2.0);
            let inside = b.0 >= self.area.l + 1.0
                && b.2 <= self.area.r - 1.0
                && b.1 >= self.area.t + 1.0
                && b.3 <= self.area.b - 1.0;
            let free = self.boxes.iter().all(|o| b.2 <= o.0 || b.0 >= o.2 || b.3 <= o.1 || b.1 >= o.3);
            if inside && free {
                self.boxes.push(b);
                return Some((x, y, anchor));
            }
        }
        None
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Pareto front
// ---------------------------------------------------------------------------------------------------------------

/// Pareto scatter with the step order of the paper's figure (x maximised, y minimised: [`StepOrder::VerticalFirst`]).
///
/// Dominated points are light grey, front points are coloured by cluster (named by `cluster_names`, legend), the
/// front is joined by a step line and each front point is annotated with its ω; `baselines` get distinct black
/// markers with labels. Every drawn point is one element with `class="point"`; baselines have `class="baseline"`.
pub fn pareto_svg(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[ParetoPoint],
    cluster_names: &[&str],
    baselines: &[LabelledPoint],
) -> String {
    pareto_svg_with(title, x_label, y_label, points, cluster_names, baselines, StepOrder::VerticalFirst)
}

/// [`pareto_svg`] with an explicit step order for the front line.
pub fn pareto_svg_with(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[ParetoPoint],
    cluster_names: &[&str],
    baselines: &[LabelledPoint],
    step: StepOrder,
) -> String {
    let finite = |x: f64, y: f64| x.is_finite() && y.is_finite();
    let pts: Vec<&ParetoPoint> = points.iter().filter(|p| finite(p.x, p.y)).collect();
    let bls: Vec<&LabelledPoint> = baselines.iter().filter(|b| finite(b.x, b.y)).collect();
    let xs = pts.iter().map(|p| p.x).chain(bls.iter().map(|b| b.x));
    let ys = pts.iter().map(|p| p.y).chain(bls.iter().map(|b| b.y));
    let (Some(xa), Some(ya)) = (Axis::from_values(xs), Axis::from_values(ys)) else {
        return no_data(title);
    };

    // Legend.
    let mut legend = Vec::new();
    if pts.iter().any(|p| !p.on_front) {
        legend.push(Entry { label: "dominated".into(), swatch: Swatch::Dot(GREY) });
    }
    let mut clusters: Vec<usize> = pts.iter().filter(|p| p.on_front).filter_map(|p| p.cluster).collect();
    clusters.sort_unstable();
    clusters.dedup();
    for &c in &clusters {
        let name = cluster_names.get(c).map(|s| s.to_string()).unwrap_or_else(|| format!("cluster {c}"));
        legend.push(Entry { label: name, swatch: Swatch::Dot(palette_colour(c)) });
    }
    let front_unclustered = pts.iter().any(|p| p.on_front && p.cluster.is_none());
    if front_unclustered {
        legend.push(Entry { label: "Pareto efficient".into(), swatch: Swatch::Dot(INK) });
    }
    let any_front = pts.iter().any(|p| p.on_front);
    if any_front {
        legend.push(Entry { label: "Pareto front".into(), swatch: Swatch::Line { colour: "#666666", dash: None } });
    }
    for (i, b) in bls.iter().enumerate() {
        legend.push(Entry { label: b.label.clone(), swatch: Swatch::Marker(i) });
    }
    if any_front {
        legend.push(Entry { label: "numbers: ω".into(), swatch: Swatch::Text });
    }

    let area = layout(&ya, &legend, 62.0);
    let mut out = xy_canvas(title, &area, (&xa, &ya), (x_label, y_label));
    // Step line through the front, sorted by x.
    let mut front: Vec<&ParetoPoint> = pts.iter().copied().filter(|p| p.on_front).collect();
    front.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    if front.len() >= 2 {
        let mut d = String::new();
        for (i, p) in front.iter().enumerate() {
            let (x, y) = (area.px(&xa, p.x), area.py(&ya, p.y));
            if i == 0 {
                let _ = write!(d, "M{x:.1},{y:.1}");
            } else {
                let prev = front[i - 1];
                let (px, py) = (area.px(&xa, prev.x), area.py(&ya, prev.y));
                match step {
                    StepOrder::VerticalFirst => {
                        let _ = write!(d, " L{px:.1},{y:.1} L{x:.1},{y:.1}");
                    }
                    StepOrder::HorizontalFirst => {
                        let _ = write!(d, " L{x:.1},{py:.1} L{x:.1},{y:.1}");
                    }
                }
            }
        }
        let _ = write!(out, r##"<path class="front-line" d="{d}" fill="none" stroke="#666666" stroke-width="1.5"/>"##);
    }
    // Dominated points below, front points on top.
    let mut placer = LabelPlacer::new(area);
    for p in pts.iter().filter(|p| !p.on_front) {
        let (x, y) = (area.px(&xa, p.x), area.py(&ya, p.y));
        let _ = write!(
            out,
            r#"<circle class="point dominated" cx="{x:.1}" cy="{y:.1}" r="3.5" fill="{GREY}" data-omega="{}"/>"#,
            esc(&fmt_sig(p.omega))
        );
    }
    for p in &front {
        let (x, y) = (area.px(&xa, p.x), area.py(&ya, p.y));
        placer.reserve(x - 5.0, y - 5.0, x + 5.0, y + 5.0);
    }
    let mut bpx = Vec::new();
    for b in &bls {
        let (x, y) = (area.px(&xa, b.x), area.py(&ya, b.y));
        placer.reserve(x - 7.0, y - 7.0, x + 7.0, y + 7.0);
        bpx.push((x, y));
    }
    for p in &front {
        let (x, y) = (area.px(&xa, p.x), area.py(&ya, p.y));
        let colour = p.cluster.map(palette_colour).unwrap_or(INK);
        let _ = write!(
            out,
            r##"<circle class="point front" cx="{x:.1}" cy="{y:.1}" r="4.5" fill="{colour}" stroke="#FFFFFF" stroke-width="0.8" data-omega="{}"/>"##,
            esc(&fmt_sig(p.omega))
        );
    }
    // Baseline labels first (they matter more), then ω annotations.
    for (i, (b, (x, y))) in bls.iter().zip(&bpx).enumerate() {
        out.push_str(&marker(i, *x, *y, 6.0, "baseline", ""));
        let label = truncate(&b.label, 24);
        if let Some((tx, ty, anchor)) = placer.place(*x + 3.0, *y, text_w(&label, 11.0), 11.0) {
            let _ = write!(
                out,
                r#"<text class="baseline-label" x="{tx:.1}" y="{ty:.1}" font-size="11" text-anchor="{anchor}">{}</text>"#,
                esc(&label)
            );
        }
    }
    for p in &front {
        if !p.omega.is_finite() {
            continue;
        }
        let (x, y) = (area.px(&xa, p.x), area.py(&ya, p.y));
        let s = format!("{:.2}", p.omega);
        if let Some((tx, ty, anchor)) = placer.place(x, y, text_w(&s, 9.0), 9.0) {
            let _ = write!(
                out,
                r##"<text class="omega" x="{tx:.1}" y="{ty:.1}" font-size="9" fill="#444444" text-anchor="{anchor}">{s}</text>"##
            );
        }
    }
    finish_xy(out, &area, &legend)
}

// ---------------------------------------------------------------------------------------------------------------
// Box plots
// ---------------------------------------------------------------------------------------------------------------

/// Five-number summary with Tukey whiskers.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxStats {
    /// First quartile.
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// Third quartile.
    pub q3: f64,
    /// Lowest sample ≥ q1 − 1.5 IQR.
    pub whisker_lo: f64,
    /// Highest sample ≤ q3 + 1.5 IQR.
    pub whisker_hi: f64,
    /// Samples outside the whiskers.
    pub outliers: Vec<f64>,
}

/// Box statistics of the finite samples (quartiles by linear interpolation); `None` when there is none.
pub fn box_stats(values: &[f64]) -> Option<BoxStats> {
    let mut v: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| {
        let pos = p * (v.len() - 1) as f64;
        let i = pos.floor() as usize;
        let j = (i + 1).min(v.len() - 1);
        let f = pos - i as f64;
        v[i] * (1.0 - f) + v[j] * f
    };
    let (q1, median, q3) = (q(0.25), q(0.5), q(0.75));
    let iqr = q3 - q1;
    let (lo_fence, hi_fence) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
    let inside: Vec<f64> = v.iter().copied().filter(|&x| x >= lo_fence && x <= hi_fence).collect();
    let whisker_lo = inside.first().copied().unwrap_or(q1).min(q1);
    let whisker_hi = inside.last().copied().unwrap_or(q3).max(q3);
    let outliers = v.iter().copied().filter(|&x| x < lo_fence || x > hi_fence).collect();
    Some(BoxStats { q1, median, q3, whisker_lo, whisker_hi, outliers })
}

/// Box plot: one box per group (median, quartiles, 1.5 IQR whiskers, outliers as dots); no legend.
pub fn boxplot_svg(title: &str, y_label: &str, groups: &[BoxGroup]) -> String {
    boxplot_svg_keyed(title, y_label, groups, &[])
}

/// [`boxplot_svg`] with a legend naming the colour keys (`key_names[k]` for `colour_key == Some(k)`).
pub fn boxplot_svg_keyed(title: &str, y_label: &str, groups: &[BoxGroup], key_names: &[&str]) -> String {
    if groups.is_empty() {
        return no_data(title);
    }
    let stats: Vec<Option<BoxStats>> = groups.iter().map(|g| box_stats(&g.values)).collect();
    let all = stats.iter().flatten().flat_map(|s| {
        let mut v = vec![s.whisker_lo, s.whisker_hi, s.q1, s.q3];
        v.extend(&s.outliers);
        v
    });
    let Some(ya) = Axis::from_values(all.collect::<Vec<_>>()) else {
        return no_data(title);
    };
    let mut legend = Vec::new();
    let mut keys: Vec<usize> = groups.iter().filter_map(|g| g.colour_key).collect();
    keys.sort_unstable();
    keys.dedup();
    if !key_names.is_empty() {
        for &k in &keys {
            let name = key_names.get(k).map(|s| s.to_string()).unwrap_or_else(|| format!("group {k}"));
            legend.push(Entry { label: name, swatch: Swatch::Band(palette_colour(k)) });
        }
    }

    // Category labels: horizontal when they fit, rotated otherwise.
    let n = groups.len();
    let probe = layout(&ya, &legend, 62.0);
    let slot = (probe.r - probe.l) / n as f64;
    let max_chars = 18;
    let labels: Vec<String> = groups.iter().map(|g| truncate(&g.label, max_chars)).collect();
    let widest = labels.iter().map(|l| text_w(l, 11.0)).fold(0.0, f64::max);
    let rotate = widest + 4.0 > slot;
    let bottom = if rotate { (widest * 0.72 + 44.0).clamp(62.0, 150.0) } else { 62.0 };
    let area = layout(&ya, &legend, bottom);
    let slot = (area.r - area.l) / n as f64;
    // With many groups only some labels fit even rotated.
    let every = if rotate { ((14.0 / slot).ceil() as usize).max(1) } else { 1 };

    let mut out = canvas(title, &area, &ya, y_label);
    let bw = (slot * 0.6).clamp(1.0, 60.0);
    for (i, (g, s)) in groups.iter().zip(&stats).enumerate() {
        let cx = area.l + slot * (i as f64 + 0.5);
        let colour = g.colour_key.map(palette_colour).unwrap_or("#7F7F7F");
        let _ = write!(out, r#"<g class="box" data-label="{}">"#, esc(&g.label));
        match s {
            None => {
                let _ = write!(
                    out,
                    r##"<text class="no-data" x="{cx:.1}" y="{:.1}" font-size="10" fill="#888888" text-anchor="middle" transform="rotate(-90 {cx:.1} {:.1})">no data</text>"##,
                    (area.t + area.b) / 2.0,
                    (area.t + area.b) / 2.0
                );
            }
            Some(s) => {
                let y = |v: f64| area.py(&ya, v);
                let (x0, x1) = (cx - bw / 2.0, cx + bw / 2.0);
                let _ = write!(
                    out,
                    r#"<line class="whisker" x1="{cx:.1}" y1="{:.1}" x2="{cx:.1}" y2="{:.1}" stroke="{INK}"/><line class="whisker" x1="{cx:.1}" y1="{:.1}" x2="{cx:.1}" y2="{:.1}" stroke="{INK}"/>"#,
                    y(s.whisker_lo),
                    y(s.q1),
                    y(s.q3),
                    y(s.whisker_hi)
                );
                for w in [s.whisker_lo, s.whisker_hi] {
                    let _ = write!(
                        out,
                        r#"<line class="cap" x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{INK}"/>"#,
                        cx - bw / 4.0,
                        y(w),
                        cx + bw / 4.0,
                        y(w)
                    );
                }
                let (top, bot) = (y(s.q3), y(s.q1));
                let _ = write!(
                    out,
                    r#"<rect class="iqr" x="{x0:.1}" y="{top:.1}" width="{:.1}" height="{:.1}" fill="{colour}" fill-opacity="0.45" stroke="{INK}"/>"#,
                    bw,
                    (bot - top).max(0.0)
                );
                let _ = write!(
                    out,
                    r#"<line class="median" x1="{x0:.1}" y1="{:.1}" x2="{x1:.1}" y2="{:.1}" stroke="{INK}" stroke-width="2"/>"#,
                    y(s.median),
                    y(s.median)
                );
                for o in &s.outliers {
                    let _ = write!(
                        out,
                        r#"<circle class="outlier" cx="{cx:.1}" cy="{:.1}" r="2.2" fill="none" stroke="{colour}"/>"#,
                        y(*o)
                    );
                }
            }
        }
        out.push_str("</g>");
        let _ = write!(
            out,
            r#"<line x1="{cx:.1}" y1="{:.1}" x2="{cx:.1}" y2="{:.1}" stroke="{INK}"/>"#,
            area.b,
            area.b + 5.0
        );
        if i % every == 0 {
            let ly = area.b + 17.0;
            if rotate {
                let _ = write!(
                    out,
                    r#"<text x="{:.1}" y="{ly:.1}" font-size="11" text-anchor="end" transform="rotate(-45 {:.1} {ly:.1})">{}</text>"#,
                    cx + 3.0,
                    cx + 3.0,
                    esc(&labels[i])
                );
            } else {
                let _ = write!(
                    out,
                    r#"<text x="{cx:.1}" y="{ly:.1}" font-size="11" text-anchor="middle">{}</text>"#,
                    esc(&labels[i])
                );
            }
        }
    }
    finish_plot(out, &area, &legend)
}

// ---------------------------------------------------------------------------------------------------------------
// Points with a linear fit
// ---------------------------------------------------------------------------------------------------------------

/// Scatter of (`xs[i]`, `ys[i]`) with optional per-point labels, an optional dotted fit line `y = slope·x + intercept`
/// and an optional shaded band given as (x, lo, hi) rows. Points have `class="point"`.
#[allow(clippy::too_many_arguments)]
pub fn fit_svg(
    title: &str,
    x_label: &str,
    y_label: &str,
    xs: &[f64],
    ys: &[f64],
    labels: &[&str],
    fit: Option<(f64, f64)>,
    band: Option<&[(f64, f64, f64)]>,
) -> String {
    let pts: Vec<(usize, f64, f64)> = xs
        .iter()
        .zip(ys)
        .enumerate()
        .filter(|(_, (x, y))| x.is_finite() && y.is_finite())
        .map(|(i, (x, y))| (i, *x, *y))
        .collect();
    let mut band_rows: Vec<(f64, f64, f64)> = band
        .unwrap_or(&[])
        .iter()
        .copied()
        .filter(|(x, lo, hi)| x.is_finite() && lo.is_finite() && hi.is_finite())
        .collect();
    band_rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let fit = fit.filter(|(m, c)| m.is_finite() && c.is_finite());

    let Some(xa) = Axis::from_values(pts.iter().map(|p| p.1).chain(band_rows.iter().map(|b| b.0)).collect::<Vec<_>>())
    else {
        return no_data(title);
    };
    let (fx0, fx1) = {
        let it = pts.iter().map(|p| p.1).chain(band_rows.iter().map(|b| b.0));
        let lo = it.clone().fold(f64::INFINITY, f64::min);
        let hi = it.fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    };
    let fit_ends: Vec<f64> = match fit {
        Some((m, c)) => vec![m * fx0 + c, m * fx1 + c],
        None => vec![],
    };
    let ys_all =
        pts.iter().map(|p| p.2).chain(band_rows.iter().flat_map(|b| [b.1, b.2])).chain(fit_ends.iter().copied());
    let Some(ya) = Axis::from_values(ys_all.collect::<Vec<_>>()) else {
        return no_data(title);
    };

    let mut legend = Vec::new();
    if !pts.is_empty() {
        legend.push(Entry { label: "data".into(), swatch: Swatch::Dot(PALETTE[0]) });
    }
    if let Some((m, c)) = fit {
        let sign = if c < 0.0 { "−" } else { "+" };
        legend.push(Entry {
            label: format!("fit: y = {}·x {sign} {}", fmt_sig(m), fmt_sig(c.abs())),
            swatch: Swatch::Line { colour: PALETTE[3], dash: Some("2 3") },
        });
    }
    if !band_rows.is_empty() {
        legend.push(Entry { label: "95 % band".into(), swatch: Swatch::Band(PALETTE[3]) });
    }

    let area = layout(&ya, &legend, 62.0);
    let mut out = xy_canvas(title, &area, (&xa, &ya), (x_label, y_label));
    if band_rows.len() >= 2 {
        let band = Series {
            label: String::new(),
            xs: band_rows.iter().map(|b| b.0).collect(),
            mean: Vec::new(),
            lo: band_rows.iter().map(|b| b.1).collect(),
            hi: band_rows.iter().map(|b| b.2).collect(),
        };
        draw_band(&mut out, &area, (&xa, &ya), &band, PALETTE[3]);
    } else if let Some((x, lo, hi)) = band_rows.first() {
        let px = area.px(&xa, *x);
        let _ = write!(
            out,
            r#"<line class="band" x1="{px:.1}" y1="{:.1}" x2="{px:.1}" y2="{:.1}" stroke="{}" stroke-opacity="0.4" stroke-width="6"/>"#,
            area.py(&ya, *lo),
            area.py(&ya, *hi),
            PALETTE[3]
        );
    }
    if let Some((m, c)) = fit {
        // Across the whole visible x range when the data span is a single x.
        let (a, b) = if fx1 > fx0 { (fx0, fx1) } else { (xa.lo, xa.hi) };
        let _ = write!(
            out,
            r#"<line class="fit" x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2" stroke-dasharray="2 3"/>"#,
            area.px(&xa, a),
            area.py(&ya, m * a + c),
            area.px(&xa, b),
            area.py(&ya, m * b + c),
            PALETTE[3]
        );
    }
    let mut placer = LabelPlacer::new(area);
    for (_, x, y) in &pts {
        let (px, py) = (area.px(&xa, *x), area.py(&ya, *y));
        placer.reserve(px - 4.5, py - 4.5, px + 4.5, py + 4.5);
    }
    for (_, x, y) in &pts {
        let _ = write!(
            out,
            r##"<circle class="point" cx="{:.1}" cy="{:.1}" r="4" fill="{}" stroke="#FFFFFF" stroke-width="0.8"/>"##,
            area.px(&xa, *x),
            area.py(&ya, *y),
            PALETTE[0]
        );
    }
    for (i, x, y) in &pts {
        let Some(l) = labels.get(*i).filter(|l| !l.is_empty()) else { continue };
        let l = truncate(l, 16);
        let (px, py) = (area.px(&xa, *x), area.py(&ya, *y));
        if let Some((tx, ty, anchor)) = placer.place(px, py, text_w(&l, 9.0), 9.0) {
            let _ = write!(
                out,
                r##"<text class="point-label" x="{tx:.1}" y="{ty:.1}" font-size="9" fill="#444444" text-anchor="{anchor}">{}</text>"##,
                esc(&l)
            );
        }
    }
    finish_xy(out, &area, &legend)
}

// ---------------------------------------------------------------------------------------------------------------
// Curves with bands
// ---------------------------------------------------------------------------------------------------------------

/// Lines (mean) with shaded bands (lo..hi), one colour per series, with a legend. Non-finite values break the line
/// and the band; a lone finite point is drawn as a dot.
pub fn curve_svg(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let Some((xa, ya)) = series_axes(series) else {
        return no_data(title);
    };
    let legend: Vec<Entry> = series
        .iter()
        .enumerate()
        .map(|(k, s)| Entry { label: s.label.clone(), swatch: Swatch::LineBand(palette_colour(k)) })
        .collect();
    let area = layout(&ya, &legend, 62.0);
    let mut out = xy_canvas(title, &area, (&xa, &ya), (x_label, y_label));
    // Bands first, under every line.
    for (k, s) in series.iter().enumerate() {
        draw_band(&mut out, &area, (&xa, &ya), s, palette_colour(k));
    }
    for (k, s) in series.iter().enumerate() {
        draw_line(
            &mut out,
            &area,
            (&xa, &ya),
            s,
            LineStyle { class: "series", colour: palette_colour(k), faint: false },
        );
    }
    finish_xy(out, &area, &legend)
}

/// Repeated runs of one quantity (e.g. training seeds): each run's curve faint (one legend entry, `runs_label`),
/// and their summary (a mean) bold with its band. `runs` use `mean` only; `summary.lo`/`hi` may be empty (no
/// band, e.g. a single run), and `band_label` names the band in the legend. Runs have `class="series run"`, the summary `class="series
/// summary"`, the band `class="band"`.
pub fn runs_svg(
    title: &str,
    x_label: &str,
    y_label: &str,
    runs: &[Series],
    runs_label: &str,
    summary: &Series,
    band_label: Option<&str>,
) -> String {
    let Some((xa, ya)) = series_axes(runs.iter().chain([summary])) else {
        return no_data(title);
    };
    let colour = PALETTE[0];
    let has_band = summary.lo.iter().zip(&summary.hi).any(|(lo, hi)| lo.is_finite() && hi.is_finite());
    let mut legend = Vec::new();
    if !runs.is_empty() {
        legend.push(Entry { label: runs_label.to_string(), swatch: Swatch::FaintLine(colour) });
    }
    legend.push(Entry { label: summary.label.clone(), swatch: Swatch::Line { colour, dash: None } });
    if let (true, Some(label)) = (has_band, band_label) {
        legend.push(Entry { label: label.to_string(), swatch: Swatch::Band(colour) });
    }
    let area = layout(&ya, &legend, 62.0);
    let mut out = xy_canvas(title, &area, (&xa, &ya), (x_label, y_label));
    draw_band(&mut out, &area, (&xa, &ya), summary, colour);
    for run in runs {
        draw_line(&mut out, &area, (&xa, &ya), run, LineStyle { class: "series run", colour, faint: true });
    }
    draw_line(&mut out, &area, (&xa, &ya), summary, LineStyle { class: "series summary", colour, faint: false });
    finish_xy(out, &area, &legend)
}

/// Value of `v` at `i`, NaN past its end (so a short `lo`/`hi` just means "no band there").
fn at(v: &[f64], i: usize) -> f64 {
    v.get(i).copied().unwrap_or(f64::NAN)
}

/// Axes covering every drawable point of `series` (finite x with a finite line value or a finite band).
fn series_axes<'a>(series: impl IntoIterator<Item = &'a Series>) -> Option<(Axis, Axis)> {
    let mut xs_all = Vec::new();
    let mut ys_all = Vec::new();
    for s in series {
        for (i, &x) in s.xs.iter().enumerate() {
            if !x.is_finite() {
                continue;
            }
            let (m, lo, hi) = (at(&s.mean, i), at(&s.lo, i), at(&s.hi, i));
            if m.is_finite() || (lo.is_finite() && hi.is_finite()) {
                xs_all.push(x);
                ys_all.extend([m, lo, hi].into_iter().filter(|v| v.is_finite()));
            }
        }
    }
    Some((Axis::from_values(xs_all)?, Axis::from_values(ys_all)?))
}

/// The shaded `lo..hi` band of `s`, one closed path per run of finite points.
fn draw_band(out: &mut String, area: &Area, (xa, ya): (&Axis, &Axis), s: &Series, colour: &str) {
    let mut run: Vec<(f64, f64, f64)> = Vec::new();
    let flush = |run: &mut Vec<(f64, f64, f64)>, out: &mut String| {
        if run.len() >= 2 {
            let mut d = String::new();
            for (i, (x, _, hi)) in run.iter().enumerate() {
                let _ = write!(d, "{}{:.1},{:.1} ", if i == 0 { "M" } else { "L" }, area.px(xa, *x), area.py(ya, *hi));
            }
            for (x, lo, _) in run.iter().rev() {
                let _ = write!(d, "L{:.1},{:.1} ", area.px(xa, *x), area.py(ya, *lo));
            }
            d.push('Z');
            let _ = write!(out, r#"<path class="band" d="{d}" fill="{colour}" fill-opacity="0.2" stroke="none"/>"#);
        }
        run.clear();
    };
    for (i, &x) in s.xs.iter().enumerate() {
        let (lo, hi) = (at(&s.lo, i), at(&s.hi, i));
        if x.is_finite() && lo.is_finite() && hi.is_finite() {
            run.push((x, lo, hi));
        } else {
            flush(&mut run, out);
        }
    }
    flush(&mut run, out);
}

/// How [`draw_line`] draws a series.
struct LineStyle<'a> {
    /// Classes of the series' group.
    class: &'a str,
    colour: &'a str,
    /// Thin and translucent (individual runs under their mean).
    faint: bool,
}

/// The line of `s.mean` as one `<g>` (named by `data-label`); non-finite values break it, lone points are dots.
fn draw_line(out: &mut String, area: &Area, (xa, ya): (&Axis, &Axis), s: &Series, style: LineStyle) {
    let mut d = String::new();
    let mut run_len = 0usize;
    let mut last = (0.0, 0.0);
    let mut dots = Vec::new();
    for (i, &x) in s.xs.iter().enumerate() {
        let m = at(&s.mean, i);
        if x.is_finite() && m.is_finite() {
            let (px, py) = (area.px(xa, x), area.py(ya, m));
            let _ = write!(d, "{}{px:.1},{py:.1} ", if run_len == 0 { "M" } else { "L" });
            run_len += 1;
            last = (px, py);
        } else {
            if run_len == 1 {
                dots.push(last);
            }
            run_len = 0;
        }
    }
    if run_len == 1 {
        dots.push(last);
    }
    let (colour, class) = (style.colour, style.class);
    let (width, opacity, r) = if style.faint { (1.2, 0.35, 2.0) } else { (2.0, 1.0, 3.0) };
    let _ = write!(
        out,
        r#"<g class="{class}" data-label="{}" opacity="{opacity}"><path class="line" d="{}" fill="none" stroke="{colour}" stroke-width="{width}" stroke-linejoin="round"/>"#,
        esc(&s.label),
        d.trim_end()
    );
    for (px, py) in dots {
        let _ = write!(out, r#"<circle cx="{px:.1}" cy="{py:.1}" r="{r}" fill="{colour}"/>"#);
    }
    out.push_str("</g>");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice() {
        let a = Axis::nice(0.0, 1.0, 6.0);
        assert_eq!(a.labels, ["0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        let a = Axis::nice(-3.0, 47.0, 6.0);
        assert_eq!(a.ticks.first(), Some(&0.0));
        assert_eq!(a.ticks.last(), Some(&40.0));
        assert_eq!((a.lo, a.hi), (-3.0, 47.0));
    }

    #[test]
    fn box_stats_match_hand_computation() {
        let s = box_stats(&[1.0, 2.0, 3.0, 4.0, 100.0]).unwrap();
        assert_eq!((s.q1, s.median, s.q3), (2.0, 3.0, 4.0));
        assert_eq!((s.whisker_lo, s.whisker_hi), (1.0, 4.0));
        assert_eq!(s.outliers, [100.0]);
        assert!(box_stats(&[f64::NAN]).is_none());
    }
}
