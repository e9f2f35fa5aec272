//! `skyfleet reproduce`: the paper's experiments with the shipped models,
//! written as DIR/report.md, one PNG a figure and DIR/figures.json.
//!
//! Every point is one in-process evaluation (`skyfleet eval`) of one policy
//! on one world; the report names the command that gives it again.

use crate::error::CommandError;
use indicatif::ProgressBar;
use plotters::prelude::*;
use policy::{Architecture, PolicyName};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use world::{Config, EvalReport};

/// Evaluation episodes' seed, as models/README.md's figures.
pub const SEED: u64 = 9_000_001;
/// Episodes a point of Table I (the figures: SPEC's 20).
const TABLE1_EPISODES: u64 = 200;

/// The learned policies with their shipped files. The first is Table I's:
/// the masked `-ego` variant, the best Enc-Dec skyfleet trains; SPEC's
/// own Enc-Dec, which stays uniform until rounding tells its depots apart
/// (docs/RESULTS.md), stands beside the variants in every figure.
const LEARNED: [(Architecture, &str, &str); 8] = [
    (
        Architecture::EncDecMaskedEgo,
        "hetgat-encdec-masked-ego.bpk",
        "Enc-Dec masked",
    ),
    (Architecture::EncDecEgo, "hetgat-encdec-ego.bpk", "Enc-Dec"),
    (Architecture::HetGat, "hetgat.bpk", "HetGAT"),
    (Architecture::HetGcn, "hetgcn.bpk", "HetGCN"),
    (
        Architecture::EncDecMasked,
        "hetgat-encdec-masked.bpk",
        SPEC_MASKED,
    ),
    (Architecture::EncDec, "hetgat-encdec.bpk", "Enc-Dec (SPEC)"),
    (
        Architecture::EncDecMaskedEgoStay,
        "hetgat-encdec-masked-ego-stay.bpk",
        STAYS,
    ),
    // `-ego`'s parameters: its file plays both.
    (
        Architecture::EncDecEgoStay,
        "hetgat-encdec-ego.bpk",
        EGO_STAYS,
    ),
];
/// Table I's network that stays where the mask fell back (issue 29's fix
/// for row 1), shown beside it.
const STAYS: &str = "Enc-Dec masked, stays";
/// The unmasked `-ego` network that stays where nothing in view is for it
/// (issue 29's one-shot gap), shown beside Table I's network too.
const EGO_STAYS: &str = "Enc-Dec, stays";
/// SPEC's masked Enc-Dec, whose fleet reward Table I shows beside the variant's.
const SPEC_MASKED: &str = "Enc-Dec masked (SPEC)";
const BASELINES: [(PolicyName, &str); 3] = [
    (PolicyName::Random, "random"),
    (PolicyName::Greedy, "greedy"),
    (PolicyName::Odla, "ODLA"),
];
// Every series of a figure gets a colour of its own.
const _: () = assert!(LEARNED.len() + BASELINES.len() <= crate::curve::COLOURS.len());

/// The paper's Table I (masked HetGAT Enc-Dec): requests, fulfilment %,
/// fleet reward, reward V1, V2, V3, each (mean, std).
const PAPER_TABLE1: [[(f64, f64); 6]; 6] = [
    [
        (51.4, 17.3),
        (92.8, 4.9),
        (372.8, 129.8),
        (47.2, 40.7),
        (127.3, 53.7),
        (198.2, 66.6),
    ],
    [
        (80.1, 5.4),
        (80.4, 5.5),
        (559.5, 107.8),
        (100.7, 69.9),
        (207.4, 43.6),
        (251.3, 40.3),
    ],
    [
        (95.0, 14.2),
        (85.5, 6.4),
        (695.8, 117.2),
        (0.0, 0.0),
        (210.3, 39.0),
        (484.2, 89.5),
    ],
    [
        (141.9, 22.1),
        (78.0, 5.3),
        (999.6, 218.6),
        (168.5, 90.4),
        (327.6, 75.7),
        (503.0, 99.1),
    ],
    [
        (151.6, 19.0),
        (81.3, 3.9),
        (963.9, 163.3),
        (149.7, 96.6),
        (328.0, 50.4),
        (486.2, 62.3),
    ],
    [
        (254.8, 12.2),
        (84.9, 2.4),
        (2099.6, 136.7),
        (377.1, 70.6),
        (501.6, 43.4),
        (1220.8, 75.0),
    ],
];

pub struct Options {
    pub out: PathBuf,
    pub models: PathBuf,
    pub quick: bool,
    pub threads: usize,
}

/// One policy as the report names it.
#[derive(Clone, Serialize)]
struct Who {
    label: String,
    policy: String,
    weights: Option<PathBuf>,
}

/// One evaluation: a figure's point.
#[derive(Serialize)]
struct Point {
    series: String,
    /// The x value (fleet size, % of depots observed) or the bar's index.
    x: f64,
    /// The world, as `DIR/configs/<world>.toml` (or a preset's name).
    world: String,
    command: String,
    weights: Option<PathBuf>,
    report: EvalReport,
}

#[derive(Serialize)]
struct Figure {
    id: String,
    title: String,
    x_label: String,
    episodes: u64,
    seed: u64,
    /// Bars (one point a policy) or lines (a series a policy).
    bars: bool,
    points: Vec<Point>,
}

struct Job {
    figure: usize,
    who: Who,
    x: f64,
    world: String,
    config: Config,
}

fn learned(models: &Path) -> Result<Vec<Who>, CommandError> {
    LEARNED
        .iter()
        .map(|(arch, file, label)| {
            let path = models.join(file);
            if !path.is_file() {
                return Err(refused!(
                    "{}: no such model (models/README.md says how each is trained; --models DIR points elsewhere)",
                    path.display()
                ));
            }
            Ok(Who {
                label: label.to_string(),
                policy: arch.name().to_string(),
                weights: Some(path),
            })
        })
        .collect()
}

fn baselines() -> Vec<Who> {
    BASELINES
        .iter()
        .map(|(p, label)| Who {
            label: label.to_string(),
            policy: p.name().to_string(),
            weights: None,
        })
        .collect()
}

fn quick_cut(cfg: &mut Config, quick: bool) {
    if quick {
        // Small budgets: at most 100 dt and 12 decisions a vehicle.
        cfg.episode.horizon = cfg.episode.horizon.min(100);
        cfg.episode.max_decisions = cfg.episode.max_decisions.min(12);
    }
}

fn preset(name: &str, quick: bool) -> Result<Config, CommandError> {
    let mut c = Config::preset(name)?;
    quick_cut(&mut c, quick);
    Ok(c)
}

/// Every figure's jobs, in report order.
/// The report's figures and the evaluations that fill them.
struct Plan {
    figures: Vec<Figure>,
    jobs: Vec<Job>,
    episodes: u64,
}

impl Plan {
    /// A new figure; returns its index.
    fn figure(&mut self, id: &str, title: &str, x_label: &str, bars: bool) -> usize {
        let episodes = self.episodes;
        self.figure_of(id, title, x_label, bars, episodes)
    }

    /// A new figure of `episodes` episodes a point; returns its index.
    fn figure_of(
        &mut self,
        id: &str,
        title: &str,
        x_label: &str,
        bars: bool,
        episodes: u64,
    ) -> usize {
        self.figures.push(Figure {
            id: id.into(),
            title: title.into(),
            x_label: x_label.into(),
            episodes,
            seed: SEED,
            bars,
            points: Vec::new(),
        });
        self.figures.len() - 1
    }

    /// Every one of `who` on `config` at `x` of figure `figure`.
    fn point(&mut self, figure: usize, who: &[Who], x: f64, world: &str, config: &Config) {
        for w in who {
            self.jobs.push(Job {
                figure,
                who: w.clone(),
                x,
                world: world.to_string(),
                config: config.clone(),
            });
        }
    }
}

fn plan(o: &Options) -> Result<(Vec<Figure>, Vec<Job>), CommandError> {
    let nets = learned(&o.models)?;
    let everyone: Vec<Who> = nets.iter().cloned().chain(baselines()).collect();
    let mut p = Plan {
        figures: Vec::new(),
        jobs: Vec::new(),
        episodes: if o.quick { 1 } else { 20 },
    };
    // Table I: the masked Enc-Dec on the six rows, the variants that stay,
    // SPEC's and the baselines beside it; the headline table, so 200
    // episodes a point (row 1's spread needs them, docs/RESULTS.md).
    let t1 = p.figure_of(
        "table1",
        "Table I: generalisation to other fleets and worlds",
        "row",
        true,
        if o.quick { 1 } else { TABLE1_EPISODES },
    );
    let label = |l: &str| nets.iter().find(move |w| w.label == l);
    let table1: Vec<Who> = std::iter::once(&nets[0])
        .chain(label(STAYS))
        .chain(label(EGO_STAYS))
        .chain(label(SPEC_MASKED))
        .chain(&everyone[nets.len()..])
        .cloned()
        .collect();
    for row in 1..=6 {
        let name = format!("table1-row{row}");
        p.point(t1, &table1, row as f64, &name, &preset(&name, o.quick)?);
    }
    // Fig. 7: one-shot; Fig. 8: on-demand, high- and low-yielding.
    for (id, title, name) in [
        (
            "fig7-one-shot",
            "Fig. 7: one-shot population (train-oneshot)",
            "train-oneshot",
        ),
        (
            "fig8-high-yield",
            "Fig. 8 (top): on-demand, high-yielding (table1-row2)",
            "table1-row2",
        ),
        (
            "fig8-low-yield",
            "Fig. 8 (bottom): on-demand, low-yielding (low-yield)",
            "low-yield",
        ),
    ] {
        let f = p.figure(id, title, "policy", true);
        let config = preset(name, o.quick)?;
        for (i, who) in everyone.iter().enumerate() {
            p.point(f, std::slice::from_ref(who), i as f64, name, &config);
        }
    }
    fleet_sizes(&mut p, &everyone, o.quick)?;
    observability(&mut p, &everyone, o.quick)?;
    Ok((p.figures, p.jobs))
}

/// Figs. 10 and 11: fleet size (1:1:1) at 10 depots k_d 5, 15 depots k_d 8,
/// and low-yielding at k_d 5 and 8.
fn fleet_sizes(p: &mut Plan, everyone: &[Who], quick: bool) -> Result<(), CommandError> {
    let sizes: &[u32] = if quick { &[3, 9] } else { &[3, 6, 9, 12, 15] };
    for (id, title, base, k_d) in [
        (
            "fig10-d10-kd5",
            "Fig. 10 (top): fleet size, 10 depots, 12 clients, k_d = 5",
            "table1-row2",
            5,
        ),
        (
            "fig10-d15-kd8",
            "Fig. 10 (bottom): fleet size, 15 depots, 12 clients, k_d = 8",
            "table1-row4",
            8,
        ),
        (
            "fig11-low-kd5",
            "Fig. 11 (top): fleet size, low-yielding, 10 depots, k_d = 5",
            "low-yield",
            5,
        ),
        (
            "fig11-low-kd8",
            "Fig. 11 (bottom): fleet size, low-yielding, 10 depots, k_d = 8",
            "low-yield",
            8,
        ),
    ] {
        let f = p.figure(id, title, "vehicles in the fleet", false);
        for &n in sizes {
            let mut c = preset(base, quick)?;
            c.world.fleet = [n / 3; 3];
            c.observation.k_d = k_d;
            c.validate().map_err(|source| CommandError::Figure {
                figure: id.to_string(),
                source,
            })?;
            p.point(f, everyone, n as f64, &format!("{id}-n{n}"), &c);
        }
    }
    Ok(())
}

/// Fig. 12: fleet reward against the share of depots observed; 15
/// vehicles, 15 depots, 12 clients.
fn observability(p: &mut Plan, everyone: &[Who], quick: bool) -> Result<(), CommandError> {
    let kds: &[u32] = if quick {
        &[3, 15]
    } else {
        &[1, 3, 5, 8, 10, 12, 15]
    };
    let f = p.figure(
        "fig12-observability",
        "Fig. 12: fleet reward against the depots observed (15 vehicles, 15 depots, 12 clients)",
        "depots observed (% of 15)",
        false,
    );
    for &k in kds {
        let mut c = preset("table1-row4", quick)?;
        c.world.fleet = [5, 5, 5];
        c.observation.k_d = k;
        c.validate().map_err(|source| CommandError::Figure {
            figure: "fig12".into(),
            source,
        })?;
        p.point(
            f,
            everyone,
            100.0 * k as f64 / 15.0,
            &format!("fig12-kd{k}"),
            &c,
        );
    }
    Ok(())
}

fn command(job: &Job, episodes: u64, out: &Path, quick: bool) -> String {
    let named = job.world.starts_with("table1-row")
        || job.world == "train-oneshot"
        || job.world == "low-yield";
    // --quick cuts every world, so its points name the cut configs.
    let world = if named && !quick {
        format!("--preset {}", job.world)
    } else {
        format!(
            "--config {}",
            out.join("configs")
                .join(format!("{}.toml", job.world))
                .display()
        )
    };
    let weights = job
        .who
        .weights
        .as_ref()
        .map(|w| format!(" --weights {}", w.display()))
        .unwrap_or_default();
    format!(
        "skyfleet eval {world} --policy {}{weights} --episodes {episodes} --seed {SEED}",
        job.who.policy
    )
}

fn evaluate(job: &Job, episodes: u64) -> Result<EvalReport, CommandError> {
    let name = PolicyName::from_name(&job.who.policy).expect("a registered policy");
    let mut controller = name.controller(
        job.who.weights.as_deref(),
        "cpu",
        0,
        policy::ActionRule::Sample,
    )?;
    Ok(policy::in_small_pool(|| {
        world::evaluate_with(
            &job.config,
            &mut controller,
            name.name(),
            episodes,
            SEED,
            |_| {},
        )
    }))
}

pub fn run(o: &Options, bar: &ProgressBar) -> Result<PathBuf, CommandError> {
    let (mut figures, jobs) = plan(o)?;
    let configs = o.out.join("configs");
    std::fs::create_dir_all(&configs).map_err(crate::error::io("creating", &configs))?;
    // Written afresh (an earlier run's, say a --quick one's, would make
    // the commands name other worlds), each once.
    let mut written = std::collections::HashSet::new();
    for job in jobs.iter().filter(|j| written.insert(j.world.clone())) {
        let path = configs.join(format!("{}.toml", job.world));
        std::fs::write(&path, job.config.to_toml()).map_err(crate::error::io("writing", &path))?;
    }
    bar.set_length(jobs.len() as u64);
    // Jobs taken in turn by `threads` workers; results land by index.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<Result<EvalReport, CommandError>>>> =
        jobs.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..o.threads.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(job) = jobs.get(i) else { break };
                    let r = evaluate(job, figures[job.figure].episodes);
                    let failed = r.is_err();
                    *results[i].lock().expect("no worker panics holding it") = Some(r);
                    bar.inc(1);
                    if failed {
                        next.store(jobs.len(), std::sync::atomic::Ordering::SeqCst);
                    }
                }
            });
        }
    });
    for (job, r) in jobs.iter().zip(results) {
        let report = match r.into_inner().expect("no worker panicked") {
            Some(r) => r?,
            None => return Err("an evaluation failed before this one ran".into()),
        };
        let episodes = figures[job.figure].episodes;
        figures[job.figure].points.push(Point {
            series: job.who.label.clone(),
            x: job.x,
            world: job.world.clone(),
            command: command(job, episodes, &o.out, o.quick),
            weights: job.who.weights.clone(),
            report,
        });
    }
    write_report(o, &figures)
}

fn ms(m: &world::MeanStd) -> String {
    format!("{:.1} ± {:.1}", m.mean, m.std)
}

fn write_report(o: &Options, figures: &[Figure]) -> Result<PathBuf, CommandError> {
    let json = o.out.join("figures.json");
    std::fs::write(&json, serde_json::to_string_pretty(&figures)?)
        .map_err(crate::error::io("writing", &json))?;
    let mut md = String::new();
    let plural = |n: u64| if n == 1 { "" } else { "s" };
    let (table, points) = (figures[0].episodes, figures[figures.len() - 1].episodes);
    let _ = writeln!(md, "# skyfleet reproduces the paper\n");
    let _ = writeln!(
        md,
        "Made by `skyfleet reproduce --out {}{}` with the models in `{}`. Table I is \
         {table} evaluation episode{} a point and every figure {points} episode{}, episode seeds from {SEED} \
         (`skyfleet eval --seed {SEED}`); each point's own command is in \
         `figures.json`, each generated world in `configs/`. `Enc-Dec masked` \
         and `Enc-Dec` are the HetGAT Enc-Dec with and without the rebalancing \
         mask, as their `-ego` variants (`hetgat-encdec-masked-ego`, \
         `hetgat-encdec-ego`: self loops, an ego -> depot relation and \
         ego-relative inputs); `(SPEC)` marks the Enc-Dec exactly as SPEC \
         builds it, which plays as random until rounding tells its depots \
         apart (docs/RESULTS.md). Random, greedy and ODLA stand beside every \
         learned policy.\n",
        o.out.display(),
        if o.quick { " --quick" } else { "" },
        o.models.display(),
        plural(table),
        plural(points),
    );
    if o.quick {
        let _ = writeln!(
            md,
            "**--quick**: one episode a point, episodes cut to 100 dt and 12 \
             decisions a vehicle, fewer sweep points. The figures test the \
             pipeline; they are not the paper's.\n"
        );
    }
    for f in figures {
        let _ = writeln!(md, "## {}\n", f.title);
        if f.id == "table1" {
            table1(&mut md, f);
        } else {
            let png = format!("{}.png", f.id);
            plot(&o.out.join(&png), f)?;
            let _ = writeln!(md, "![{}]({png})\n", f.title);
            points_table(&mut md, f);
        }
        let mut models: Vec<String> = f
            .points
            .iter()
            .filter_map(|p| p.weights.as_ref().map(|w| w.display().to_string()))
            .collect();
        models.sort();
        models.dedup();
        let _ = writeln!(
            md,
            "Seeds: episodes from {SEED}, {} a point. Models: {}. A point's command, e.g.: `{}`\n",
            f.episodes,
            models.join(", "),
            f.points.first().map_or("", |p| p.command.as_str())
        );
    }
    let path = o.out.join("report.md");
    std::fs::write(&path, md).map_err(crate::error::io("writing", &path))?;
    Ok(path)
}

fn table1(md: &mut String, f: &Figure) {
    let _ = writeln!(
        md,
        "The masked HetGAT Enc-Dec (`hetgat-encdec-masked-ego`), unchanged \
         from its one-shot training, on every row (each cell: skyfleet / paper), with the fleet \
         reward beside it of the same weights as `hetgat-encdec-masked-ego-stay` (which stays \
         at its own depot where the mask falls back: row 1's fix, docs/RESULTS.md), of the \
         unmasked `hetgat-encdec-ego-stay` (which stays there wherever nothing in view is for \
         it: the one-shot gap's variant), of SPEC's masked Enc-Dec (`hetgat-encdec-masked`) \
         and of the baselines.\n"
    );
    let _ = writeln!(
        md,
        "| row | requests | fulfilment % | fleet reward | reward V1 | reward V2 | reward V3 | -stay | -ego-stay | SPEC's masked | random | greedy | ODLA |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for row in 1..=6 {
        let at = |label: &str| {
            f.points
                .iter()
                .find(|p| p.x == row as f64 && p.series == label)
        };
        let Some(ours) = at(LEARNED[0].2) else {
            continue;
        };
        let r = &ours.report;
        let paper = PAPER_TABLE1[row - 1];
        let cells = [
            &r.requests,
            &r.fulfilment_pct,
            &r.fleet_reward,
            &r.reward_by_class[0],
            &r.reward_by_class[1],
            &r.reward_by_class[2],
        ];
        let mut line = format!("| {row} |");
        for (c, (pm, ps)) in cells.iter().zip(paper) {
            let _ = write!(line, " {} / {pm:.1} ± {ps:.1} |", ms(c));
        }
        for b in [STAYS, EGO_STAYS, SPEC_MASKED, "random", "greedy", "ODLA"] {
            let _ = write!(
                line,
                " {} |",
                at(b).map_or("-".into(), |p| ms(&p.report.fleet_reward))
            );
        }
        let _ = writeln!(md, "{line}");
    }
    let _ = writeln!(md);
}

fn points_table(md: &mut String, f: &Figure) {
    let first = if f.bars { "world" } else { f.x_label.as_str() };
    let _ = writeln!(
        md,
        "| {first} | policy | fleet reward | % of ODLA's | fulfilment % | requests |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for p in &f.points {
        let x = if f.bars {
            p.world.clone()
        } else {
            format!("{:.0}", p.x)
        };
        // The share the paper's figures and issue 29's targets are read in.
        let odla = f
            .points
            .iter()
            .find(|o| o.series == "ODLA" && o.world == p.world)
            .map(|o| o.report.fleet_reward.mean);
        let share = match odla {
            Some(o) if o > 0.0 => format!("{:.1}", 100.0 * p.report.fleet_reward.mean / o),
            _ => "-".into(),
        };
        let _ = writeln!(
            md,
            "| {x} | {} | {} | {share} | {} | {} |",
            p.series,
            ms(&p.report.fleet_reward),
            ms(&p.report.fulfilment_pct),
            ms(&p.report.requests)
        );
    }
    let _ = writeln!(md);
}

/// Reads one metric of a report.
type Metric = fn(&EvalReport) -> &world::MeanStd;

/// Two panels: fleet reward and fulfilment, mean ± std, bars or lines.
fn plot(path: &Path, f: &Figure) -> Result<(), CommandError> {
    crate::curve::register_font()?;
    let err = |e: &dyn std::fmt::Display| format!("plotting {}: {e}", path.display());
    let root = BitMapBackend::new(path, (1100, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = root
        .titled(&f.title, ("sans-serif", 18))
        .map_err(|e| err(&e))?;
    let panels = root.split_evenly((1, 2));
    let mut series: Vec<String> = Vec::new();
    for p in &f.points {
        if !series.contains(&p.series) {
            series.push(p.series.clone());
        }
    }
    let metrics: [(&str, Metric); 2] = [
        ("fleet reward", |r| &r.fleet_reward),
        ("fulfilment %", |r| &r.fulfilment_pct),
    ];
    for (panel, (name, get)) in panels.iter().zip(metrics) {
        let ys = f.points.iter().map(|p| get(&p.report));
        let top = ys.map(|m| m.mean + m.std).fold(1.0f64, f64::max) * 1.1;
        let bottom = f
            .points
            .iter()
            .map(|p| get(&p.report).mean - get(&p.report).std)
            .fold(0.0f64, f64::min);
        let (x0, x1) = if f.bars {
            (-0.6, f.points.len() as f64 - 0.4)
        } else {
            let xs = f.points.iter().map(|p| p.x);
            let lo = xs.clone().fold(f64::MAX, f64::min);
            let hi = xs.fold(f64::MIN, f64::max);
            let pad = ((hi - lo) * 0.05).max(0.5);
            (lo - pad, hi + pad)
        };
        let mut chart = ChartBuilder::on(panel)
            .margin(14)
            .x_label_area_size(if f.bars { 70 } else { 36 })
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, bottom..top)
            .map_err(|e| err(&e))?;
        let labels: Vec<String> = f.points.iter().map(|p| p.series.clone()).collect();
        let bar_label = |x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        let mut mesh = chart.configure_mesh();
        mesh.y_desc(name).light_line_style(RGBColor(235, 235, 235));
        if f.bars {
            mesh.x_labels(labels.len() + 1)
                .x_label_formatter(&bar_label);
        } else {
            mesh.x_desc(&f.x_label);
        }
        mesh.draw().map_err(|e| err(&e))?;
        for (k, s) in series.iter().enumerate() {
            let colour = crate::curve::COLOURS[k % crate::curve::COLOURS.len()];
            let pts: Vec<(f64, f64, f64)> = f
                .points
                .iter()
                .enumerate()
                .filter(|(_, p)| &p.series == s)
                .map(|(i, p)| {
                    let m = get(&p.report);
                    (if f.bars { i as f64 } else { p.x }, m.mean, m.std)
                })
                .collect();
            if f.bars {
                chart
                    .draw_series(pts.iter().map(|&(x, y, _)| {
                        Rectangle::new([(x - 0.35, 0.0), (x + 0.35, y)], colour.filled())
                    }))
                    .map_err(|e| err(&e))?;
            } else {
                chart
                    .draw_series(LineSeries::new(
                        pts.iter().map(|&(x, y, _)| (x, y)),
                        colour.stroke_width(2),
                    ))
                    .map_err(|e| err(&e))?
                    .label(s.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2))
                    });
            }
            chart
                .draw_series(pts.iter().map(|&(x, y, sd)| {
                    ErrorBar::new_vertical(x, y - sd, y, y + sd, colour.stroke_width(1), 6)
                }))
                .map_err(|e| err(&e))?;
        }
        if !f.bars {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 11))
                .draw()
                .map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
