//! Drawings of a world as the paper's Figs. 5 and 9 show it: depots with
//! their queued payloads by class, clients, vehicles by capacity class with
//! their current legs, and the time, deliveries and fleet reward. One frame
//! as SVG or PNG, an episode as an animated GIF or a frame sequence.

use crate::error::CommandError;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use world::World;
use world::replay::Replay;

/// Capacity class 1, 2, 3 (vehicles), and payload size 1, 2, 3 (queues).
pub const CLASS_COLOURS: [RGBColor; 3] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
];
/// Clients: the one shape drawn in this grey.
pub const CLIENT_GREY: RGBColor = RGBColor(150, 150, 150);
const SIZE: (u32, u32) = (760, 800);
const GIF_SIZE: (u32, u32) = (608, 640);

/// What one frame drew, for the caller and the tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Drawn {
    pub depots: usize,
    pub clients: usize,
    pub vehicles: usize,
    /// Vehicles drawn with the leg they fly now.
    pub legs: usize,
    /// Payloads drawn in depot queues.
    pub queued: usize,
}

/// The caption line: time, deliveries, reward.
pub fn caption(world: &World, who: &str) -> String {
    let s = world.stats();
    format!(
        "episode {}  t = {}  requests {}  delivered {}  fleet reward {:.1}{}",
        world.episode(),
        world.time(),
        s.requests,
        s.delivered,
        s.fleet_reward,
        if who.is_empty() {
            String::new()
        } else {
            format!("  ({who})")
        }
    )
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    world: &World,
    title: &str,
    path: &Path,
) -> Result<Drawn, CommandError> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| crate::error::draw(path)(e);
    let g = world.config().world.grid_size as f64;
    let (w, _) = root.dim_in_pixel();
    let font = |px: u32| ("sans-serif", (px * w / SIZE.0).max(8) as f64);
    root.fill(&WHITE).map_err(err)?;
    let (plot, legend) = root.split_vertically(root.dim_in_pixel().1 - 30 * w / SIZE.0);
    let mut chart = ChartBuilder::on(&plot)
        .caption(title, font(16))
        .margin(12)
        .x_label_area_size(28)
        .y_label_area_size(28)
        .build_cartesian_2d(0.0..g, 0.0..g)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_labels(7)
        .y_labels(7)
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    let mut drawn = Drawn::default();
    let n_depots = world.depots().len();
    let nodes = world.nodes();
    chart
        .draw_series(
            nodes[n_depots..]
                .iter()
                .map(|p| Circle::new((p.x, p.y), 4, CLIENT_GREY.filled())),
        )
        .map_err(err)?;
    drawn.clients = nodes.len() - n_depots;
    let t = world.time();
    for v in world.vehicles() {
        if let Some(leg) = v.leg_at(t) {
            let colour = CLASS_COLOURS[v.capacity as usize - 1];
            chart
                .draw_series(LineSeries::new(
                    [(leg.from.x, leg.from.y), (leg.to.x, leg.to.y)],
                    colour.stroke_width(2),
                ))
                .map_err(err)?;
            drawn.legs += 1;
        }
    }
    // A depot: a black square; its queue: one small square a payload,
    // coloured by its size class, in a row above it.
    let h = 0.35;
    let q = 0.32;
    for (d, depot) in world.depots().iter().enumerate() {
        let p = nodes[d];
        chart
            .draw_series([Rectangle::new(
                [(p.x - h, p.y - h), (p.x + h, p.y + h)],
                BLACK.filled(),
            )])
            .map_err(err)?;
        chart
            .draw_series(depot.queue.iter().enumerate().map(|(i, r)| {
                let x = p.x - h + i as f64 * (q + 0.06);
                let colour = CLASS_COLOURS[(r.size.clamp(1, 3) - 1) as usize];
                Rectangle::new(
                    [(x, p.y + h + 0.1), (x + q, p.y + h + 0.1 + q)],
                    colour.filled(),
                )
            }))
            .map_err(err)?;
        drawn.queued += depot.queue.len();
        let queue: String = depot
            .queue
            .iter()
            .map(|r| char::from(b'0' + r.size))
            .collect();
        let label = format!("D{d} [{queue}] λ{:.3}", depot.lambda);
        let x = if p.x > 0.75 * g {
            p.x - 0.6 - 0.33 * label.chars().count() as f64
        } else {
            p.x + 0.6
        };
        chart
            .draw_series([Text::new(label, (x, p.y - 0.2), font(11).into_font())])
            .map_err(err)?;
    }
    drawn.depots = n_depots;
    for (i, (v, pos)) in world.vehicles().iter().zip(world.positions()).enumerate() {
        let colour = CLASS_COLOURS[v.capacity as usize - 1];
        chart
            .draw_series([TriangleMarker::new((pos.x, pos.y), 7, colour.filled())])
            .map_err(err)?;
        chart
            .draw_series([Text::new(
                format!("v{i}"),
                (pos.x - 0.3, pos.y - 0.9),
                font(10).into_font(),
            )])
            .map_err(err)?;
    }
    drawn.vehicles = world.vehicles().len();
    let mut x = 20 * w as i32 / SIZE.0 as i32;
    for (k, c) in CLASS_COLOURS.iter().enumerate() {
        legend
            .draw(&TriangleMarker::new((x, 12), 6, c.filled()))
            .map_err(err)?;
        let text = format!("class {}: vehicle / payload of size {}", k + 1, k + 1);
        legend
            .draw(&Text::new(text, (x + 10, 5), font(11).into_font()))
            .map_err(err)?;
        x += 240 * w as i32 / SIZE.0 as i32;
    }
    root.present().map_err(err)?;
    Ok(drawn)
}

/// A file's extension, lower case.
pub fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// One frame, as the file's extension says (svg or png).
pub fn frame(world: &World, title: &str, path: &Path) -> Result<Drawn, CommandError> {
    crate::curve::register_font()?;
    match extension(path).as_str() {
        "svg" => draw(
            &SVGBackend::new(path, SIZE).into_drawing_area(),
            world,
            title,
            path,
        ),
        "png" => draw(
            &BitMapBackend::new(path, SIZE).into_drawing_area(),
            world,
            title,
            path,
        ),
        other => Err(refused!(
            "{}: a frame is drawn as .svg or .png, not `.{other}`",
            path.display()
        )),
    }
}

/// Frames of one recorded episode: every `every`-th active timestep, and the end.
pub fn episode_frames(
    replay: &Replay,
    episode: u64,
    every: usize,
    mut each: impl FnMut(&World, usize) -> Result<(), CommandError>,
) -> Result<usize, CommandError> {
    let total = replay.episode(episode)?.steps.len() + 1;
    let mut k = 0;
    let mut drawn = 0;
    replay.play(episode, |w| {
        let last = k + 1 == total;
        if k % every.max(1) == 0 || last {
            each(w, drawn)?;
            drawn += 1;
        }
        k += 1;
        Ok(())
    })?;
    Ok(drawn)
}

/// A whole episode as an animated GIF; returns the frame count.
pub fn animate_gif(
    replay: &Replay,
    episode: u64,
    every: usize,
    path: &Path,
    mut tick: impl FnMut(),
) -> Result<usize, CommandError> {
    crate::curve::register_font()?;
    let who = replay.policy.clone();
    let root = BitMapBackend::gif(path, GIF_SIZE, 120)
        .map_err(crate::error::draw(path))?
        .into_drawing_area();
    episode_frames(replay, episode, every, |w, _| {
        draw(&root, w, &caption(w, &who), path)?;
        tick();
        Ok(())
    })
}

/// A whole episode as numbered SVG or PNG frames in `dir`.
pub fn write_frames(
    replay: &Replay,
    episode: u64,
    every: usize,
    dir: &Path,
    ext: &str,
    mut tick: impl FnMut(),
) -> Result<usize, CommandError> {
    if !matches!(ext, "svg" | "png") {
        return Err(refused!("frames are drawn as svg or png, not `{ext}`"));
    }
    std::fs::create_dir_all(dir).map_err(crate::error::io("creating", dir))?;
    let who = replay.policy.clone();
    episode_frames(replay, episode, every, |w, i| {
        frame(
            w,
            &caption(w, &who),
            &dir.join(format!("frame-{i:05}.{ext}")),
        )?;
        tick();
        Ok(())
    })
}
