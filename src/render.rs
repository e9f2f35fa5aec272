//! A rendered snapshot of one world at one active timestep, as SVG.

use plotters::prelude::*;
use world::World;

const CLASS_COLOURS: [RGBColor; 3] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
];

/// Draws depots (squares, with their queue as request sizes), clients
/// (grey dots), and vehicles (by capacity class) with their current legs.
pub fn snapshot_svg(world: &World, title: &str, path: &std::path::Path) -> Result<(), String> {
    let g = world.config().world.grid_size as f64;
    crate::curve::register_font()?;
    let root = SVGBackend::new(path, (760, 800)).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| format!("rendering {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(28)
        .y_label_area_size(28)
        .build_cartesian_2d(0.0..g, 0.0..g)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_labels(7)
        .y_labels(7)
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    let n_depots = world.depots().len();
    let nodes = world.nodes();
    // Clients.
    chart
        .draw_series(
            nodes[n_depots..]
                .iter()
                .map(|p| Circle::new((p.x, p.y), 4, RGBColor(150, 150, 150).filled())),
        )
        .map_err(|e| err(&e))?;
    // Vehicle legs in flight.
    let t = world.time();
    for v in world.vehicles() {
        if let Some(leg) = v.leg_at(t) {
            let colour = CLASS_COLOURS[v.capacity as usize - 1];
            chart
                .draw_series(LineSeries::new(
                    [(leg.from.x, leg.from.y), (leg.to.x, leg.to.y)],
                    colour.stroke_width(2),
                ))
                .map_err(|e| err(&e))?;
        }
    }
    // Depots with their queues.
    for (d, depot) in world.depots().iter().enumerate() {
        let p = nodes[d];
        let h = 0.35;
        chart
            .draw_series([Rectangle::new(
                [(p.x - h, p.y - h), (p.x + h, p.y + h)],
                BLACK.filled(),
            )])
            .map_err(|e| err(&e))?;
        let queue: String = depot
            .queue
            .iter()
            .map(|r| char::from(b'0' + r.size))
            .collect();
        let label = format!("D{d} [{queue}] λ{:.3}", depot.lambda);
        // Labels near the right edge go to the left of their depot.
        let x = if p.x > 0.7 * g {
            p.x - 0.6 - 0.33 * label.chars().count() as f64
        } else {
            p.x + 0.6
        };
        chart
            .draw_series([Text::new(
                label,
                (x, p.y + 0.3),
                ("sans-serif", 11).into_font(),
            )])
            .map_err(|e| err(&e))?;
    }
    // Vehicles where they are now.
    for (i, (v, pos)) in world.vehicles().iter().zip(world.positions()).enumerate() {
        let colour = CLASS_COLOURS[v.capacity as usize - 1];
        chart
            .draw_series([TriangleMarker::new((pos.x, pos.y), 7, colour.filled())])
            .map_err(|e| err(&e))?;
        chart
            .draw_series([Text::new(
                format!("v{i}"),
                (pos.x - 0.3, pos.y - 0.9),
                ("sans-serif", 10).into_font(),
            )])
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
