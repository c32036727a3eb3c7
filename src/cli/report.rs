//! `autograsp report`: one PNG that tells what the policy saw and did in a
//! recorded trial, in the spirit of the paper's Fig. 7.

use std::io::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::Context;
use clap::Args;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::recording::{FORCES, JOINTS, Recording, Step, load_frame};

/// Picture width, pixels.
pub const WIDTH: u32 = 1800;
/// Picture height, pixels.
pub const HEIGHT: u32 = 1750;
const HEADER_H: u32 = 110;
const GRID_H: u32 = 800;
const MAX_MOMENTS: usize = 8;
/// Steps of history shown before each moment.
const BEFORE: u64 = 30;

/// Draw a recorded trial (`run --record DIR` or `demo --record DIR`) as one
/// PNG: a header (device, rate, latency, counts), a grid of 4–8 moments
/// (wrist image, the 30 force traces and 6 joint positions over the 30 steps
/// before, the predicted chunk after) and a timeline of the whole trial.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The recording directory.
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    /// The PNG to write (a new file).
    #[arg(long, value_name = "FILE.png")]
    out: PathBuf,
    /// Moments to show, as step numbers (at most 8; default: evenly spaced).
    #[arg(long, value_name = "STEP,...", value_delimiter = ',')]
    at: Vec<u64>,
    /// How many evenly spaced moments (4–8) when --at is not given.
    #[arg(long, value_name = "N", default_value_t = 6, value_parser = clap::value_parser!(u8).range(4..=8))]
    moments: u8,
}

/// Joint colours; the five fingers share theirs with the force traces.
const COLORS: [RGBColor; JOINTS] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];
const JOINT_LABELS: [&str; JOINTS] = [
    "index",
    "middle",
    "ring",
    "pinky",
    "thumb flexor",
    "thumb rotator",
];
const FINGERS: [&str; 5] = ["index", "middle", "ring", "pinky", "thumb"];
const FONT: &str = "sans-serif";

fn register_fonts() -> anyhow::Result<()> {
    static ONCE: Once = Once::new();
    let mut ok = true;
    ONCE.call_once(|| {
        ok = plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        )
        .is_ok()
            && plotters::style::register_font(
                FONT,
                FontStyle::Bold,
                epaint_default_fonts::HACK_REGULAR,
            )
            .is_ok();
    });
    anyhow::ensure!(ok, "the embedded font did not load");
    Ok(())
}

/// Errors of plotters' drawing, as text (its error type borrows the backend).
fn draw_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the report: {e}")
}

/// Run `report`.
pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.at.len() <= MAX_MOMENTS,
        "--at takes at most {MAX_MOMENTS} steps, got {}",
        a.at.len()
    );
    let rec = Recording::open(&a.dir)?;
    if let Some(p) = &rec.meta_problem {
        tracing::warn!("{p}; drawing without it");
    }
    if rec.skipped_lines > 0 {
        tracing::warn!(
            "{} lines of steps.jsonl skipped (truncated or invalid)",
            rec.skipped_lines
        );
    }
    let moments = pick_moments(&rec, &a.at, usize::from(a.moments));
    let png = render(&rec, &moments)?;
    write_new(&a.out, &png)?;
    println!(
        "report of {} steps ({} moments) written to {}",
        rec.steps.len(),
        moments.len(),
        a.out.display()
    );
    Ok(())
}

/// Write `bytes` to a new file (never over an existing one or through a
/// symlink).
fn write_new(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .with_context(|| format!("cannot create {} (it must not exist yet)", path.display()))?;
    f.write_all(bytes)
        .and_then(|()| f.flush())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The moments: the recorded steps nearest to `at`, or `n` evenly spaced.
pub fn pick_moments(rec: &Recording, at: &[u64], n: usize) -> Vec<u64> {
    let steps = &rec.steps;
    if steps.is_empty() {
        return Vec::new();
    }
    let mut out: Vec<u64> = if at.is_empty() {
        let n = n.clamp(1, MAX_MOMENTS).min(steps.len());
        (0..n)
            .map(|i| steps[((2 * i + 1) * steps.len()) / (2 * n)].step)
            .collect()
    } else {
        at.iter()
            .map(|&want| {
                let i = steps.partition_point(|s| s.step < want);
                let cands = [i.checked_sub(1), (i < steps.len()).then_some(i)];
                let best = cands
                    .into_iter()
                    .flatten()
                    .min_by_key(|&j| steps[j].step.abs_diff(want))
                    .map_or(want, |j| steps[j].step);
                if best != want {
                    tracing::warn!("step {want} is not recorded; showing step {best}");
                }
                best
            })
            .collect()
    };
    out.dedup();
    out
}

fn summary_lines(rec: &Recording) -> Vec<String> {
    let m = &rec.meta;
    let hz = rec.hz();
    let period_ms = hz.map(|h| 1e3 / h);
    let n = rec.steps.len();
    let (first, last) = (rec.steps.first(), rec.steps.last());
    let span = match (first, last) {
        (Some(a), Some(b)) => b.t - a.t + period_ms.unwrap_or(0.0) / 1e3,
        _ => 0.0,
    };
    let expected = last.map_or(0, |l| l.step + 1);
    let missing = expected.saturating_sub(n as u64);
    let chunks: Vec<u64> = rec
        .steps
        .iter()
        .filter_map(|s| s.chunk.as_ref().map(|c| s.step - c.from_step))
        .collect();
    let count = |f: &dyn Fn(&Step) -> bool| rec.steps.iter().filter(|s| f(s)).count();
    let misses = count(&|s| s.deadline_miss);
    let no_link = count(&|s| s.link != "up");
    let no_cmd = count(&|s| s.command.is_none());
    let stale = count(&|s| !s.proprio_fresh);
    let mut lags = chunks.clone();
    lags.sort_unstable();
    let q = |p: f64| -> Option<u64> {
        (!lags.is_empty()).then(|| lags[(((lags.len() - 1) as f64) * p).round() as usize])
    };
    let latency = match (q(0.5), q(0.99)) {
        (Some(a), Some(b)) => {
            let ms = |l: u64| {
                period_ms.map_or(String::new(), |p| {
                    format!(" (< {:.0} ms)", (l + 1) as f64 * p)
                })
            };
            format!(
                "chunk latency p50 {a} steps{}, p99 {b} steps{} — arrival step − observation step, from the recording (inference times are not recorded)",
                ms(a),
                ms(b)
            )
        }
        _ => "no chunk recorded".to_string(),
    };
    let opt = |v: Option<usize>| v.map_or("?".to_string(), |v| v.to_string());
    vec![
        format!("autograsp trial report — {}", rec.dir.display()),
        format!(
            "device: {}   rate: {}   {} steps over {:.2} s   history p = {}, chunk k = {}, ensemble m = {}, frames {}×{}",
            m.device.as_deref().unwrap_or("not recorded"),
            hz.map_or("?".into(), |h| format!("{h:.1} Hz")),
            n,
            span,
            opt(m.history),
            opt(m.chunk),
            m.ensemble_m.map_or("?".into(), |v| v.to_string()),
            opt(m.image_width),
            opt(m.image_height),
        ),
        format!(
            "counts: {} chunks, {misses} deadline misses, {no_link} steps without link, {no_cmd} steps without a command, {stale} stale proprio samples, {missing} steps missing, {} unreadable lines{}",
            chunks.len(),
            rec.skipped_lines,
            rec.meta_problem
                .as_ref()
                .map_or(String::new(), |_| ", meta.json unreadable".into())
        ),
        latency,
    ]
}

/// Pad a value range so that a flat series still gets an axis.
fn padded(lo: f64, hi: f64) -> Range<f64> {
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return 0.0..1.0;
    }
    let span = hi - lo;
    let pad = if span > 1e-6 { span * 0.08 } else { 1.0 };
    (lo - pad)..(hi + pad)
}

fn bounds<'a>(vals: impl IntoIterator<Item = &'a f32>) -> (f64, f64) {
    vals.into_iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(f64::from(*v)), hi.max(f64::from(*v)))
        })
}

/// Where a frame goes once plotters is done.
struct Blit {
    step: u64,
    x: i32,
    y: i32,
    w: u32,
    h: u32,
}

/// Render the report to PNG bytes.
pub fn render(rec: &Recording, moments: &[u64]) -> anyhow::Result<Vec<u8>> {
    register_fonts()?;
    let mut buf = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    let mut blits = Vec::new();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let (header, rest) = root.split_vertically(HEADER_H);
        let (grid, timeline) = rest.split_vertically(GRID_H);
        draw_header(&header, rec)?;
        draw_grid(&grid, rec, moments, &mut blits)?;
        draw_timeline(&timeline, rec, moments)?;
        root.present().map_err(draw_err)?;
    }
    for b in &blits {
        blit_frame(&mut buf, rec, b);
    }
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &buf,
        WIDTH,
        HEIGHT,
        image::ExtendedColorType::Rgb8,
    )
    .context("encoding the report PNG")?;
    Ok(png)
}

fn blit_frame(buf: &mut [u8], rec: &Recording, b: &Blit) {
    let Some(step) = rec.step(b.step) else { return };
    let max_w = rec
        .meta
        .image_width
        .map_or(4096, |w| w.clamp(1, 4096) as u32);
    let max_h = rec
        .meta
        .image_height
        .map_or(4096, |h| h.clamp(1, 4096) as u32);
    let Some(img) = load_frame(&rec.frame_path(step), max_w, max_h) else {
        return;
    };
    let (iw, ih) = img.dimensions();
    if iw == 0 || ih == 0 {
        return;
    }
    // Fit inside the box, keep the aspect ratio, centre.
    let scale = f64::min(
        f64::from(b.w) / f64::from(iw),
        f64::from(b.h) / f64::from(ih),
    );
    let (w, h) = (
        ((f64::from(iw) * scale) as u32).max(1),
        ((f64::from(ih) * scale) as u32).max(1),
    );
    let img = image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle);
    let x0 = b.x + (b.w.saturating_sub(w) / 2) as i32;
    let y0 = b.y + (b.h.saturating_sub(h) / 2) as i32;
    for (x, y, px) in img.enumerate_pixels() {
        let (px_x, px_y) = (x0 + x as i32, y0 + y as i32);
        if px_x < 0 || px_y < 0 || px_x as u32 >= WIDTH || px_y as u32 >= HEIGHT {
            continue;
        }
        let o = ((px_y as u32 * WIDTH + px_x as u32) * 3) as usize;
        buf[o..o + 3].copy_from_slice(&px.0);
    }
}

fn draw_header(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    rec: &Recording,
) -> anyhow::Result<()> {
    let lines = summary_lines(rec);
    for (i, l) in lines.iter().enumerate() {
        let (size, y) = if i == 0 {
            (26, 10)
        } else {
            (17, 20 + 22 * i as i32)
        };
        area.draw(&Text::new(l.as_str(), (16, y), (FONT, size).into_font()))
            .map_err(draw_err)?;
    }
    Ok(())
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

fn draw_grid(
    area: &Area<'_>,
    rec: &Recording,
    moments: &[u64],
    blits: &mut Vec<Blit>,
) -> anyhow::Result<()> {
    let (w, _) = area.dim_in_pixel();
    if moments.is_empty() {
        area.draw(&Text::new(
            "no valid step in steps.jsonl: nothing to show",
            (20, 20),
            (FONT, 22).into_font(),
        ))
        .map_err(draw_err)?;
        return Ok(());
    }
    let cols = moments.len();
    let col_w = w / cols as u32;
    let (ox, oy) = (area.get_base_pixel().0, area.get_base_pixel().1);
    let k = chunk_rows(rec);
    for (c, &m) in moments.iter().enumerate() {
        let col = area
            .clone()
            .shrink(((c as u32) * col_w, 0), (col_w, GRID_H));
        let rows = col.split_by_breakpoints([] as [u32; 0], [185, 390, 595]);
        let origin = (ox + (c as u32 * col_w) as i32, oy);
        draw_wrist(&rows[0], rec, m, (origin, col_w), blits)?;
        // The recorded samples of the 30 steps up to the moment (x = 0).
        let window: Vec<(f64, &[f32])> = (m.saturating_sub(BEFORE - 1)..=m)
            .filter_map(|s| {
                rec.step(s)
                    .map(|l| (s as f64 - m as f64, l.proprio.as_slice()))
            })
            .collect();
        draw_forces(&rows[1], &window)?;
        draw_joints(&rows[2], &window)?;
        draw_chunk(&rows[3], rec, m, k)?;
    }
    Ok(())
}

/// Rows of a predicted chunk: the recorded `chunk`, or the first recorded
/// chunk's length, or 20.
fn chunk_rows(rec: &Recording) -> usize {
    rec.meta
        .chunk
        .or_else(|| {
            rec.steps
                .iter()
                .find_map(|s| s.chunk.as_ref().map(|c| c.values.len()))
        })
        .unwrap_or(20)
        .clamp(1, 4096)
}

/// `{x:.0}`: an axis label without decimals.
fn whole(v: &f64) -> String {
    format!("{v:.0}")
}

/// A chart of one moment's panel, axes drawn.
fn moment_chart<'a, 'b>(
    area: &'a Area<'b>,
    caption: impl AsRef<str>,
    (x, x_desc, x_labels): (Range<f64>, &str, usize),
    (y, y_desc): (Range<f64>, &str),
) -> anyhow::Result<Chart<'a, 'b>> {
    let mut ch = ChartBuilder::on(area)
        .caption(caption, (FONT, 15))
        .margin(6)
        .x_label_area_size(30)
        .y_label_area_size(46)
        .build_cartesian_2d(x, y)
        .map_err(draw_err)?;
    ch.configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 13))
        .x_labels(x_labels)
        .x_label_formatter(&whole)
        .y_labels(5)
        .max_light_lines(0)
        .draw()
        .map_err(draw_err)?;
    Ok(ch)
}

/// a) The wrist image: its caption and frame box now, the frame itself
/// queued in `blits` (drawn once plotters is done). `origin` is the
/// column's top-left pixel in the picture, `col_w` its width.
fn draw_wrist(
    area: &Area<'_>,
    rec: &Recording,
    m: u64,
    (origin, col_w): ((i32, i32), u32),
    blits: &mut Vec<Blit>,
) -> anyhow::Result<()> {
    let t = rec.step(m).map_or(f64::NAN, |s| s.t);
    area.draw(&Text::new(
        format!("a) wrist camera, step {m} (t = {t:.2} s)"),
        (8, 4),
        (FONT, 15).into_font(),
    ))
    .map_err(draw_err)?;
    let (bx, by, bw, bh) = (8, 24, col_w.saturating_sub(16), 155u32);
    area.draw(&Rectangle::new(
        [(bx - 1, by - 1), (bx + bw as i32, by + bh as i32)],
        BLACK.mix(0.3),
    ))
    .map_err(draw_err)?;
    let frame_ok = rec.step(m).is_some_and(|s| rec.frame_path(s).is_file());
    if frame_ok {
        blits.push(Blit {
            step: m,
            x: origin.0 + bx,
            y: origin.1 + by,
            w: bw,
            h: bh,
        });
    } else {
        area.draw(&Text::new(
            "frame missing",
            (bx + 10, by + 60),
            (FONT, 15).into_font(),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

/// The x range of the history panels: the 30 steps up to the moment.
fn history_x() -> Range<f64> {
    -(BEFORE as f64 - 1.0)..0.0
}

/// b) The 30 force traces before the moment.
fn draw_forces(area: &Area<'_>, window: &[(f64, &[f32])]) -> anyhow::Result<()> {
    let (_, hi) = bounds(window.iter().flat_map(|(_, r)| r[JOINTS..].iter()));
    let mut ch = moment_chart(
        area,
        "b) fingertip forces (30 sites)",
        (history_x(), "steps before the moment", 4),
        (0.0..(hi * 1.08).max(1.0), "counts"),
    )?;
    for site in 0..FORCES {
        let color = COLORS[(site / 6).min(4)];
        ch.draw_series(LineSeries::new(
            window
                .iter()
                .map(|(x, r)| (*x, f64::from(r[JOINTS + site]))),
            color.mix(0.8).stroke_width(1),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

/// c) The 6 joint positions before the moment.
fn draw_joints(area: &Area<'_>, window: &[(f64, &[f32])]) -> anyhow::Result<()> {
    let (lo, hi) = bounds(window.iter().flat_map(|(_, r)| r[..JOINTS].iter()));
    let mut ch = moment_chart(
        area,
        "c) joint positions (measured)",
        (history_x(), "steps before the moment", 4),
        (padded(lo, hi), "degrees"),
    )?;
    for (j, color) in COLORS.iter().enumerate() {
        ch.draw_series(LineSeries::new(
            window.iter().map(|(x, r)| (*x, f64::from(r[j]))),
            color.stroke_width(2),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

/// d) The chunk predicted from the moment (or the newest before it), from
/// the moment on; `k` rows wide.
fn draw_chunk(area: &Area<'_>, rec: &Recording, m: u64, k: usize) -> anyhow::Result<()> {
    let chunk = rec.chunk_from(m).map(|c| (m, c)).or_else(|| {
        rec.steps
            .iter()
            .take_while(|s| s.step <= m)
            .filter_map(|s| s.chunk.as_ref())
            .max_by_key(|c| c.from_step)
            .map(|c| (c.from_step, c))
    });
    let caption = match chunk {
        Some((from, _)) if from == m => "d) predicted chunk from this step".to_string(),
        Some((from, _)) => format!("d) chunk from step {from} (none from {m})"),
        None => "d) no chunk predicted yet".to_string(),
    };
    let pts: Vec<(f64, [f32; JOINTS])> = chunk.map_or(Vec::new(), |(from, c)| {
        c.values
            .iter()
            .enumerate()
            .map(|(i, r)| ((from + i as u64) as f64 - m as f64, *r))
            .filter(|(x, _)| *x >= 0.0)
            .collect()
    });
    let (lo, hi) = bounds(pts.iter().flat_map(|(_, r)| r.iter()));
    let mut ch = moment_chart(
        area,
        caption,
        (0.0..(k as f64 - 1.0).max(1.0), "steps ahead", 5),
        (padded(lo, hi), "target, degrees"),
    )?;
    for (j, color) in COLORS.iter().enumerate() {
        ch.draw_series(LineSeries::new(
            pts.iter().map(|(x, r)| (*x, f64::from(r[j]))),
            color.stroke_width(2),
        ))
        .map_err(draw_err)?;
    }
    Ok(())
}

fn draw_timeline(area: &Area<'_>, rec: &Recording, moments: &[u64]) -> anyhow::Result<()> {
    let steps = &rec.steps;
    let (t0, t1) = match (steps.first(), steps.last()) {
        (Some(a), Some(b)) => (a.t, b.t.max(a.t + 1e-3)),
        _ => (0.0, 1.0),
    };
    let dt = rec.hz().map_or(0.0, |h| 1.0 / h);
    let (title, rest) = area.split_vertically(34);
    title
        .draw(&Text::new(
            "Timeline of the whole trial (vertical lines: the moments above)",
            (16, 8),
            (FONT, 20).into_font(),
        ))
        .map_err(draw_err)?;
    let panels = rest.split_by_breakpoints([1460], [290, 500, 650]);
    let tl = Timeline {
        rec,
        moments,
        x: t0..(t1 + dt),
    };
    tl.joints(&panels[0])?;
    legend(&panels[1], &JOINT_LABELS, "joints")?;
    tl.forces(&panels[2])?;
    legend(&panels[3], &FINGERS, "fingers")?;
    tl.provenance(&panels[4])?;
    let w = if dt > 0.0 {
        dt
    } else {
        (t1 - t0) / steps.len().max(1) as f64
    };
    tl.bands(&panels[6], w)
}

/// The timeline's panels: the whole trial on one time axis `x`, seconds,
/// with the moments marked.
struct Timeline<'r> {
    rec: &'r Recording,
    moments: &'r [u64],
    x: Range<f64>,
}

impl Timeline<'_> {
    /// A panel's chart over `y`, axes and moments drawn; `whole_y` labels
    /// the y axis with that many whole numbers.
    fn chart<'a, 'b>(
        &self,
        area: &'a Area<'b>,
        caption: &str,
        (y, y_desc): (Range<f64>, &str),
        whole_y: Option<usize>,
    ) -> anyhow::Result<Chart<'a, 'b>> {
        let mut ch = ChartBuilder::on(area)
            .caption(caption, (FONT, 16))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(56)
            .build_cartesian_2d(self.x.clone(), y.clone())
            .map_err(draw_err)?;
        let mut mesh = ch.configure_mesh();
        mesh.x_desc("time, s")
            .y_desc(y_desc)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .max_light_lines(0);
        if let Some(n) = whole_y {
            mesh.y_labels(n).y_label_formatter(&whole);
        }
        mesh.draw().map_err(draw_err)?;
        mark(&mut ch, self.rec, self.moments, &y)?;
        Ok(ch)
    }

    /// Joints: commanded (thick) and measured (thin).
    fn joints(&self, area: &Area<'_>) -> anyhow::Result<()> {
        let steps = &self.rec.steps;
        let (lo, hi) = bounds(
            steps
                .iter()
                .flat_map(|s| s.joints().iter().chain(s.command.iter().flatten())),
        );
        let mut ch = self.chart(
            area,
            "Joint positions: commanded (thick) and measured (thin)",
            (padded(lo, hi), "degrees"),
            None,
        )?;
        for (j, color) in COLORS.iter().enumerate() {
            for seg in segments(steps, |s| s.command.map(|c| c[j])) {
                ch.draw_series(LineSeries::new(seg, color.stroke_width(3)))
                    .map_err(draw_err)?;
            }
            for seg in segments(steps, |s| Some(s.proprio[j])) {
                ch.draw_series(LineSeries::new(seg, color.mix(0.9).stroke_width(1)))
                    .map_err(draw_err)?;
            }
        }
        Ok(())
    }

    /// Summed force per finger.
    fn forces(&self, area: &Area<'_>) -> anyhow::Result<()> {
        let sums: Vec<(f64, [f64; 5])> = self
            .rec
            .steps
            .iter()
            .map(|s| {
                let mut f = [0f64; 5];
                for (i, v) in s.forces().iter().enumerate() {
                    f[(i / 6).min(4)] += f64::from(*v);
                }
                (s.t, f)
            })
            .collect();
        let hi = sums
            .iter()
            .flat_map(|(_, f)| f.iter())
            .fold(0f64, |m, v| m.max(*v));
        let mut ch = self.chart(
            area,
            "Summed force per finger (6 sites each)",
            (0.0..(hi * 1.08).max(1.0), "counts"),
            None,
        )?;
        for (f, color) in COLORS.iter().take(5).enumerate() {
            ch.draw_series(LineSeries::new(
                sums.iter().map(|(t, s)| (*t, s[f])),
                color.stroke_width(2),
            ))
            .map_err(draw_err)?;
        }
        Ok(())
    }

    /// Chunk provenance: how many steps each fresh chunk took to arrive.
    fn provenance(&self, area: &Area<'_>) -> anyhow::Result<()> {
        let lags: Vec<(f64, f64)> = self
            .rec
            .steps
            .iter()
            .filter_map(|s| {
                s.chunk
                    .as_ref()
                    .map(|c| (s.t, (s.step - c.from_step) as f64))
            })
            .collect();
        let hi = lags.iter().fold(0f64, |m, (_, l)| m.max(*l));
        let mut ch = self.chart(
            area,
            "Chunk provenance: steps from the observation to the chunk's arrival (0 = the step's own chunk)",
            (-0.5..(hi + 0.5).max(1.5), "steps"),
            Some(4),
        )?;
        ch.draw_series(
            lags.iter()
                .map(|p| Circle::new(*p, 3, RGBColor(31, 119, 180).filled())),
        )
        .map_err(draw_err)?;
        Ok(())
    }

    /// Bands: deadline misses, link state, stale proprio, missing steps;
    /// each step `w` seconds wide.
    fn bands(&self, area: &Area<'_>, w: f64) -> anyhow::Result<()> {
        let rows = BAND_ROWS;
        let mut ch = ChartBuilder::on(area)
            .caption(
                "Bands: deadline miss (red), link silent (orange) / disconnected (black) / up (green), stale proprio (grey), step not recorded (purple)",
                (FONT, 16),
            )
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(110)
            .build_cartesian_2d(self.x.clone(), 0.0..rows.len() as f64)
            .map_err(draw_err)?;
        ch.configure_mesh()
            .x_desc("time, s")
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .y_labels(rows.len() * 2 + 1)
            .y_label_formatter(&|y| {
                let i = (y - 0.5).round();
                if (y - 0.5 - i).abs() < 1e-6 && (0.0..rows.len() as f64).contains(&i) {
                    rows[i as usize].to_string()
                } else {
                    String::new()
                }
            })
            .disable_y_mesh()
            .draw()
            .map_err(draw_err)?;
        ch.draw_series(band_rects(&self.rec.steps, w))
            .map_err(draw_err)?;
        Ok(())
    }
}

/// The band rows, bottom to top.
const BAND_ROWS: [&str; 4] = ["missing", "stale proprio", "link", "deadline miss"];

/// One rectangle per run of consecutive steps in the same state, so a
/// long trial draws as many rectangles as it has changes.
fn band_rects(steps: &[Step], w: f64) -> Vec<Rectangle<(f64, f64)>> {
    let mut rects: Vec<Rectangle<(f64, f64)>> = Vec::new();
    let mut runs: [Option<(f64, f64, RGBColor)>; 4] = [None; 4];
    let flush = |row: usize, run: Option<(f64, f64, RGBColor)>, rects: &mut Vec<_>| {
        if let Some((a, b, color)) = run {
            rects.push(Rectangle::new(
                [(a, row as f64 + 0.15), (b, row as f64 + 0.85)],
                color.filled(),
            ));
        }
    };
    let mut prev: Option<&Step> = None;
    for s in steps {
        let gap = prev.is_some_and(|p| p.step + 1 != s.step);
        for (row, state) in band_states(s).into_iter().enumerate().skip(1) {
            let cur = &mut runs[row];
            match (state, *cur) {
                (Some(c), Some((a, _, rc))) if rc == c && !gap => *cur = Some((a, s.t + w, c)),
                (Some(c), old) => {
                    flush(row, old, &mut rects);
                    *cur = Some((s.t, s.t + w, c));
                }
                (None, old) => {
                    flush(row, old, &mut rects);
                    *cur = None;
                }
            }
        }
        if let (true, Some(p)) = (gap, prev) {
            // Steps not recorded between two recorded ones.
            flush(0, Some((p.t + w, s.t, RGBColor(148, 103, 189))), &mut rects);
        }
        prev = Some(s);
    }
    for (row, run) in runs.into_iter().enumerate() {
        flush(row, run, &mut rects);
    }
    rects
}

/// A step's colour in each band row (None: not shown); the first row,
/// steps not recorded, comes from the gaps between steps.
fn band_states(s: &Step) -> [Option<RGBColor>; 4] {
    let link = match s.link.as_str() {
        "up" => RGBColor(120, 200, 120),
        "silent" => RGBColor(255, 160, 40),
        _ => RGBColor(30, 30, 30),
    };
    [
        None,
        (!s.proprio_fresh).then_some(RGBColor(150, 150, 150)),
        Some(link),
        s.deadline_miss.then_some(RGBColor(214, 39, 40)),
    ]
}

type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The moments as vertical lines on a timeline panel.
fn mark(
    ch: &mut Chart<'_, '_>,
    rec: &Recording,
    moments: &[u64],
    y: &Range<f64>,
) -> anyhow::Result<()> {
    for &m in moments {
        if let Some(s) = rec.step(m) {
            ch.draw_series(LineSeries::new(
                [(s.t, y.start), (s.t, y.end)],
                BLACK.mix(0.35).stroke_width(1),
            ))
            .map_err(draw_err)?;
        }
    }
    Ok(())
}

/// Runs of consecutive steps where `f` has a value.
fn segments(steps: &[Step], f: impl Fn(&Step) -> Option<f32>) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let mut prev: Option<u64> = None;
    for s in steps {
        match f(s) {
            Some(v) if prev.is_none_or(|p| p + 1 == s.step) || cur.is_empty() => {
                cur.push((s.t, f64::from(v)));
            }
            Some(v) => {
                out.push(std::mem::take(&mut cur));
                cur.push((s.t, f64::from(v)));
            }
            None => {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
        }
        prev = Some(s.step);
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn legend(area: &Area<'_>, labels: &[&str], title: &str) -> anyhow::Result<()> {
    area.draw(&Text::new(title, (12, 40), (FONT, 16).into_font()))
        .map_err(draw_err)?;
    for (i, l) in labels.iter().enumerate() {
        let y = 68 + 24 * i as i32;
        area.draw(&Rectangle::new([(12, y), (40, y + 6)], COLORS[i].filled()))
            .map_err(draw_err)?;
        area.draw(&Text::new(*l, (48, y - 6), (FONT, 15).into_font()))
            .map_err(draw_err)?;
    }
    Ok(())
}
