//! Training curves (fleet reward against decisions, as the paper's Fig. 6)
//! drawn from one or more runs' metrics.jsonl.

use crate::error::CommandError;
use plotters::prelude::*;
use std::path::Path;

/// (decisions, window fleet reward, evaluation fleet reward) of each update.
pub type Curve = Vec<(f64, f64, Option<f64>)>;

/// A run's curve from its metrics.jsonl.
pub fn read_metrics(path: &Path) -> Result<Curve, CommandError> {
    let text = std::fs::read_to_string(path).map_err(crate::error::io("reading", path))?;
    text.lines()
        .enumerate()
        .map(|(i, line)| {
            let row: learner::report::MetricsRow = serde_json::from_str(line)
                .map_err(crate::error::parse(path, format_args!("line {}", i + 1)))?;
            Ok((
                row.decisions as f64,
                row.fleet_reward,
                row.eval_fleet_reward,
            ))
        })
        .collect()
}

/// One colour a series, for the curves and the reproduce figures.
pub const COLOURS: [RGBColor; 11] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(80, 80, 80),
    RGBColor(23, 190, 207),
    RGBColor(188, 189, 34),
    RGBColor(227, 119, 194),
    RGBColor(0, 0, 0),
];

/// The plots' text face: plotters draws bitmap text with ab_glyph from a
/// TrueType file (Debian's fonts-dejavu-core, which scripts/setup.sh
/// installs, or `SKYFLEET_FONT`), read once.
pub fn register_font() -> Result<(), CommandError> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let candidates = std::env::var_os("SKYFLEET_FONT")
            .map(std::path::PathBuf::from)
            .into_iter()
            .chain(
                [
                    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                    "/usr/share/fonts/TTF/DejaVuSans.ttf",
                    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                ]
                .map(std::path::PathBuf::from),
            );
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                // Registered for the life of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                    .map_err(|_| format!("{} is not a TrueType font", path.display()));
            }
        }
        Err(
            "no font for the plots' text: install Debian's fonts-dejavu-core \
             (./scripts/setup.sh does) or set SKYFLEET_FONT to a .ttf file"
                .into(),
        )
    })
    .clone()
    .map_err(CommandError::Refused)
}

/// Draws each named run's training-window reward (thin) and evaluation
/// reward (points joined) on one chart: PNG when `out` ends in `.png`,
/// SVG otherwise.
pub fn draw(runs: &[(String, Curve)], out: &Path) -> Result<(), CommandError> {
    register_font()?;
    let size = (900, 560);
    if out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"))
    {
        plot(BitMapBackend::new(out, size).into_drawing_area(), runs, out)
    } else {
        plot(SVGBackend::new(out, size).into_drawing_area(), runs, out)
    }
}

fn plot<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    runs: &[(String, Curve)],
    out: &Path,
) -> Result<(), CommandError>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Display| format!("drawing {}: {e}", out.display());
    let xmax = runs
        .iter()
        .flat_map(|(_, r)| r.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let ys = runs
        .iter()
        .flat_map(|(_, r)| r.iter().flat_map(|p| [Some(p.1), p.2]).flatten());
    let (ymin, ymax) = ys.fold((f64::MAX, f64::MIN), |(a, b), y| (a.min(y), b.max(y)));
    let (ymin, ymax) = if ymin > ymax {
        (0.0, 1.0)
    } else {
        (ymin.min(0.0), ymax * 1.05 + 1e-9)
    };
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("fleet reward during training", ("sans-serif", 20))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..xmax, ymin..ymax)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("decisions")
        .y_desc("fleet reward per episode")
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, (name, rows)) in runs.iter().enumerate() {
        let c = COLOURS[i % COLOURS.len()];
        chart
            .draw_series(LineSeries::new(
                rows.iter().map(|p| (p.0, p.1)),
                c.mix(0.35),
            ))
            .map_err(|e| err(&e))?
            .label(format!("{name} (training episodes)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.mix(0.35)));
        let evals: Vec<(f64, f64)> = rows.iter().filter_map(|p| p.2.map(|e| (p.0, e))).collect();
        chart
            .draw_series(LineSeries::new(evals.clone(), c.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(format!("{name} (evaluation, fixed seeds)"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        chart
            .draw_series(evals.iter().map(|&p| Circle::new(p, 3, c.filled())))
            .map_err(|e| err(&e))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
