//! Running a scenario without a server: step it, sample its trajectory, and
//! write the samples as CSV and the picture as SVG, like the paper's figures.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::Path;

use formation_core::{LeaderMode, Metrics, ObstacleShape, SimEvent, Vec2, World};

/// One sample of the world.
#[derive(Debug, Clone)]
pub struct Sample {
    pub tick: u64,
    pub time: f64,
    pub leader: Vec2,
    pub vehicles: Vec<formation_core::VehicleState>,
    pub handles: Vec<Vec2>,
    pub errors: Vec<f64>,
    pub metrics: Metrics,
}

/// A sampled run, with what the metrics did over all of it.
#[derive(Debug, Clone, Default)]
pub struct Trajectory {
    pub samples: Vec<Sample>,
    /// The smallest clearance seen at any step.
    pub min_clearance: Option<f64>,
    /// Every contact and fault event, in order.
    pub events: Vec<SimEvent>,
}

impl Trajectory {
    pub fn last(&self) -> Option<&Sample> {
        self.samples.last()
    }
}

fn sample(world: &World) -> Sample {
    Sample {
        tick: world.tick(),
        time: world.time(),
        leader: world.leader_position(),
        vehicles: world.vehicles().to_vec(),
        handles: world.handle_points().to_vec(),
        errors: world.formation_errors().to_vec(),
        metrics: *world.metrics(),
    }
}

/// Steps `world` until `duration` sim seconds have passed, keeping every
/// `every`-th state. `progress` is called with each sample.
pub fn run(world: &mut World, duration: f64, every: u64, mut progress: impl FnMut(&Sample)) -> Trajectory {
    let every = every.max(1);
    let steps = (duration / world.params().dt).round() as u64;
    let mut t = Trajectory::default();
    let note = |t: &mut Trajectory, world: &World| {
        if let Some(c) = world.metrics().min_clearance {
            t.min_clearance = Some(t.min_clearance.map_or(c, |m: f64| m.min(c)));
        }
        t.events.extend(world.events().iter().filter(|e| !matches!(e, SimEvent::LeaderArrived { .. })).cloned());
    };
    note(&mut t, world);
    t.samples.push(sample(world));
    for _ in 0..steps {
        world.step();
        note(&mut t, world);
        if world.tick().is_multiple_of(every) {
            let s = sample(world);
            progress(&s);
            t.samples.push(s);
        }
    }
    t
}

/// Writes one row per vehicle per sample.
pub fn write_csv(t: &Trajectory, out: &mut impl Write) -> io::Result<()> {
    writeln!(out, "tick,time,vehicle,x,y,theta,speed,omega,handle_x,handle_y,formation_error,leader_x,leader_y")?;
    for s in &t.samples {
        for (i, v) in s.vehicles.iter().enumerate() {
            let h = s.handles[i];
            writeln!(
                out,
                "{},{},{},{},{},{},{},{},{},{},{},{},{}",
                s.tick,
                s.time,
                i + 1,
                v.x,
                v.y,
                v.theta,
                v.speed,
                v.omega,
                h.x,
                h.y,
                s.errors[i],
                s.leader.x,
                s.leader.y
            )?;
        }
    }
    Ok(())
}

/// Writes one row per sample with the world's metrics.
pub fn write_metrics_csv(t: &Trajectory, out: &mut impl Write) -> io::Result<()> {
    writeln!(out, "tick,time,formation_error_max,formation_error_rms,min_clearance,contacts,active_contacts,faulted")?;
    for s in &t.samples {
        let m = &s.metrics;
        let c = m.min_clearance.map(|c| c.to_string()).unwrap_or_default();
        writeln!(
            out,
            "{},{},{},{},{},{},{},{}",
            m.tick, m.time, m.formation_error_max, m.formation_error_rms, c, m.contacts, m.active_contacts, m.faulted
        )?;
    }
    Ok(())
}

const COLOURS: &[&str] =
    &["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f"];

/// Where the plot is on the page: the world's lower-left corner `lo`
/// at the margin, `s` pixels a unit, y up.
struct Frame {
    lo: Vec2,
    hi: Vec2,
    w: f64,
    h: f64,
    margin: f64,
    s: f64,
}

impl Frame {
    /// The frame that shows every sampled handle point and the leader,
    /// with a margin of 8 % (at least 5 units).
    fn fitting(t: &Trajectory) -> Frame {
        let mut min = Vec2::new(f64::INFINITY, f64::INFINITY);
        let mut max = -min;
        let mut grow = |p: Vec2| {
            min = min.inf(&p);
            max = max.sup(&p);
        };
        for s in &t.samples {
            grow(s.leader);
            s.handles.iter().for_each(|h| grow(*h));
        }
        let (lo, hi) = (min, max);
        let pad = ((hi - lo).amax() * 0.08).max(5.0);
        let (lo, hi) = (lo - Vec2::new(pad, pad), hi + Vec2::new(pad, pad));
        let (w, h) = (900.0, 900.0 * ((hi.y - lo.y) / (hi.x - lo.x)).clamp(0.4, 1.6));
        let margin = 50.0;
        let sx = (w - 2.0 * margin) / (hi.x - lo.x);
        let sy = (h - 2.0 * margin) / (hi.y - lo.y);
        Frame { lo, hi, w, h, margin, s: sx.min(sy) }
    }

    /// A world point on the page.
    fn px(&self, p: Vec2) -> (f64, f64) {
        (self.margin + (p.x - self.lo.x) * self.s, self.h - self.margin - (p.y - self.lo.y) * self.s)
    }
}

/// Draws the obstacles, the leader's path, every vehicle's trajectory, the
/// starts (filled) and the final formation with its links, as SVG.
pub fn svg(t: &Trajectory, world: &World, title: &str) -> String {
    let f = Frame::fitting(t);
    let (w, h, margin) = (f.w, f.h, f.margin);
    let mut o = String::new();
    let _ = writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(o, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        o,
        r##"<defs><clipPath id="plot"><rect x="{margin}" y="{margin}" width="{:.1}" height="{:.1}"/></clipPath></defs>"##,
        w - 2.0 * margin,
        h - 2.0 * margin
    );
    axes(&mut o, &f);
    let _ = writeln!(o, r#"<g clip-path="url(#plot)">"#);
    for (_, shape) in world.obstacles().iter() {
        let _ = writeln!(o, "{}", obstacle_svg(shape, &|p| f.px(p), f.s));
    }
    leader_path(&mut o, &f, t, world);
    formation(&mut o, &f, t, world);
    let _ = writeln!(o, "</g>");
    let _ = writeln!(
        o,
        r##"<rect x="{margin}" y="{margin}" width="{:.1}" height="{:.1}" fill="none" stroke="#333"/>"##,
        w - 2.0 * margin,
        h - 2.0 * margin
    );
    let last = t.last().map(|s| s.metrics).unwrap_or_default();
    let clearance = t.min_clearance.map_or("none in range".to_string(), |c| format!("{c:.2}"));
    let _ = writeln!(
        o,
        r##"<text x="{margin}" y="20" font-size="15" fill="#111">{} — t = {:.0} s, max error {:.2}, min clearance {}, contacts {}</text>"##,
        xml_escape(title),
        last.time,
        last.formation_error_max,
        clearance,
        last.contacts
    );
    let _ = writeln!(
        o,
        r##"<text x="{margin}" y="38" fill="#555">filled: starts; rings: final bodies with heading; dashed blue: leader path; grey: formation links</text>"##
    );
    let _ = writeln!(o, "</svg>");
    o
}

/// A grid with ticks at round numbers.
fn axes(o: &mut String, f: &Frame) {
    let (lo, hi, w, h, margin) = (f.lo, f.hi, f.w, f.h, f.margin);
    let step = nice_step((hi - lo).amax() / 8.0);
    let _ = writeln!(o, r##"<g stroke="#ddd" stroke-width="1">"##);
    let mut x = (lo.x / step).ceil() * step;
    while x <= hi.x {
        let (a, _) = f.px(Vec2::new(x, lo.y));
        let _ = writeln!(o, r#"<line x1="{a:.1}" y1="{margin}" x2="{a:.1}" y2="{:.1}"/>"#, h - margin);
        let _ = writeln!(
            o,
            r##"<text x="{a:.1}" y="{:.1}" text-anchor="middle" stroke="none" fill="#555">{x}</text>"##,
            h - margin + 16.0
        );
        x += step;
    }
    let mut y = (lo.y / step).ceil() * step;
    while y <= hi.y {
        let (_, b) = f.px(Vec2::new(lo.x, y));
        let _ = writeln!(o, r#"<line x1="{margin}" y1="{b:.1}" x2="{:.1}" y2="{b:.1}"/>"#, w - margin);
        let _ = writeln!(
            o,
            r##"<text x="{:.1}" y="{:.1}" text-anchor="end" stroke="none" fill="#555">{y}</text>"##,
            margin - 6.0,
            b + 4.0
        );
        y += step;
    }
    let _ = writeln!(o, "</g>");
}

/// The leader's path as sampled, and its waypoints.
fn leader_path(o: &mut String, f: &Frame, t: &Trajectory, world: &World) {
    let path: Vec<String> = t
        .samples
        .iter()
        .map(|p| {
            let (a, b) = f.px(p.leader);
            format!("{a:.1},{b:.1}")
        })
        .collect();
    let _ = writeln!(
        o,
        r##"<polyline points="{}" fill="none" stroke="#0050ff" stroke-width="1.5" stroke-dasharray="6 3"/>"##,
        path.join(" ")
    );
    if let LeaderMode::Path { waypoints, .. } = &world.leader().mode {
        for wp in waypoints {
            let (a, b) = f.px(*wp);
            let _ =
                writeln!(o, r##"<rect x="{:.1}" y="{:.1}" width="6" height="6" fill="#0050ff"/>"##, a - 3.0, b - 3.0);
        }
    }
}

/// Every vehicle's trajectory (every n/200-th of a large formation), the
/// starts, and the final formation with its links, headings and the leader.
fn formation(o: &mut String, f: &Frame, t: &Trajectory, world: &World) {
    let px = |p: Vec2| f.px(p);
    let n = t.samples.first().map_or(0, |s| s.handles.len());
    let stride = (n / 200).max(1);
    for i in (0..n).step_by(stride) {
        let c = COLOURS[i % COLOURS.len()];
        let pts: Vec<String> = t
            .samples
            .iter()
            .map(|p| {
                let (a, b) = px(p.handles[i]);
                format!("{a:.1},{b:.1}")
            })
            .collect();
        let _ = writeln!(o, r#"<polyline points="{}" fill="none" stroke="{c}" stroke-width="1.2"/>"#, pts.join(" "));
    }
    let (Some(first), Some(last)) = (t.samples.first(), t.samples.last()) else {
        return;
    };
    let formation = world.formation();
    for i in (0..n).step_by(stride) {
        for j in formation.spec().vehicles[i].neighbours.iter().map(|l| l.index) {
            let (a, b) = px(last.handles[i]);
            let (c, d) = px(last.handles[j]);
            let _ = writeln!(
                o,
                r##"<line x1="{a:.1}" y1="{b:.1}" x2="{c:.1}" y2="{d:.1}" stroke="#888" stroke-width="0.8"/>"##
            );
        }
    }
    let r = (world.params().vehicle.body_radius * f.s).max(2.5);
    for i in (0..n).step_by(stride) {
        let c = COLOURS[i % COLOURS.len()];
        let (a, b) = px(first.handles[i]);
        let _ = writeln!(o, r#"<circle cx="{a:.1}" cy="{b:.1}" r="{r:.1}" fill="{c}"/>"#);
        let v = last.vehicles[i];
        let (a, b) = px(v.position());
        let (hx, hy) = px(last.handles[i]);
        let _ =
            writeln!(o, r#"<circle cx="{a:.1}" cy="{b:.1}" r="{r:.1}" fill="white" stroke="{c}" stroke-width="1.5"/>"#);
        let _ =
            writeln!(o, r#"<line x1="{a:.1}" y1="{b:.1}" x2="{hx:.1}" y2="{hy:.1}" stroke="{c}" stroke-width="1.5"/>"#);
        if n <= 30 {
            let _ =
                writeln!(o, r##"<text x="{:.1}" y="{:.1}" fill="#222">{}</text>"##, a + r + 2.0, b - r - 2.0, i + 1);
        }
    }
    let (a, b) = px(last.leader);
    let _ = writeln!(
        o,
        r##"<path d="M{a:.1},{:.1} L{:.1},{:.1} L{:.1},{:.1} Z" fill="#0050ff"/>"##,
        b - 7.0,
        a - 6.0,
        b + 5.0,
        a + 6.0,
        b + 5.0
    );
}

fn obstacle_svg(shape: &ObstacleShape, px: &impl Fn(Vec2) -> (f64, f64), scale: f64) -> String {
    let style = r##"fill="#b8b8b8" stroke="#555" stroke-width="1""##;
    let poly = |pts: &[Vec2]| {
        pts.iter()
            .map(|p| {
                let (a, b) = px(*p);
                format!("{a:.1},{b:.1}")
            })
            .collect::<Vec<_>>()
            .join(" ")
    };
    match shape {
        ObstacleShape::Circle { center, radius } => {
            let (a, b) = px(*center);
            format!(r#"<circle cx="{a:.1}" cy="{b:.1}" r="{:.1}" {style}/>"#, radius * scale)
        }
        ObstacleShape::Rectangle { center, half_extents, angle } => {
            let (s, c) = angle.sin_cos();
            let corner = |sx: f64, sy: f64| {
                let d = Vec2::new(sx * half_extents.x, sy * half_extents.y);
                center + Vec2::new(c * d.x - s * d.y, s * d.x + c * d.y)
            };
            let pts = [corner(-1.0, -1.0), corner(1.0, -1.0), corner(1.0, 1.0), corner(-1.0, 1.0)];
            format!(r#"<polygon points="{}" {style}/>"#, poly(&pts))
        }
        ObstacleShape::Polygon { vertices } => format!(r#"<polygon points="{}" {style}/>"#, poly(vertices)),
        ObstacleShape::Polyline { vertices } => {
            format!(r##"<polyline points="{}" fill="none" stroke="#555" stroke-width="3"/>"##, poly(vertices))
        }
    }
}

fn nice_step(raw: f64) -> f64 {
    let p = 10f64.powf(raw.max(1e-9).log10().floor());
    let m = raw / p;
    p * if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Runs `world` and writes `NAME.csv`, `NAME-metrics.csv` and `NAME.svg`
/// into `dir`.
pub fn run_and_write(
    world: &mut World,
    name: &str,
    duration: f64,
    every: u64,
    dir: &Path,
    progress: impl FnMut(&Sample),
) -> io::Result<Trajectory> {
    let t = run(world, duration, every, progress);
    std::fs::create_dir_all(dir)?;
    let mut csv = io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}.csv")))?);
    write_csv(&t, &mut csv)?;
    csv.flush()?;
    let mut m = io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}-metrics.csv")))?);
    write_metrics_csv(&t, &mut m)?;
    m.flush()?;
    std::fs::write(dir.join(format!("{name}.svg")), svg(&t, world, name))?;
    Ok(t)
}
