//! Hand-written SVG figures in the style of the paper's augmentation figure: the original
//! trajectory as red points, the relabelled one as a blue line, the inserted agent (the
//! paper's, or the official virtual car) as dashed boxes over time, the other agents as grey
//! boxes, and the drive path.

use std::fmt::Write as _;

use crate::augment::{AugmentedFrame, Outcome};
use crate::frame::{Agent, GtFrame};
use crate::geometry::{AgentBox, Plane, Vec2};
use crate::insertion::Role;
use crate::official::virtual_car::Geometry;

/// Pixels per metre.
const SCALE: f32 = 9.0;
/// Space around the content (m).
const MARGIN_M: f32 = 4.0;
/// Height reserved for the title and the legend (px).
const TITLE_PX: f32 = 44.0;
const LEGEND_PX: f32 = 26.0;
/// Inserted-agent boxes are drawn every this many steps.
const AGENT_EVERY: usize = 3;
/// Smallest view (m), so that panels of a grid mostly share one size.
const MIN_WIDTH_M: f32 = 46.0;
const MIN_HEIGHT_M: f32 = 60.0;
/// Ego box size (m).
const EGO_WIDTH: f32 = 1.85;
const EGO_LENGTH: f32 = 4.08;

struct View {
    min: Vec2,
    max: Vec2,
}

impl View {
    fn px(&self, p: Vec2) -> (f32, f32) {
        (
            (p.x - self.min.x) * SCALE,
            TITLE_PX + (self.max.y - p.y) * SCALE,
        )
    }

    fn contains(&self, p: Vec2) -> bool {
        (self.min.x..=self.max.x).contains(&p.x) && (self.min.y..=self.max.y).contains(&p.y)
    }

    fn points(&self, pts: &[Vec2]) -> String {
        let mut s = String::new();
        for p in pts {
            let (x, y) = self.px(*p);
            let _ = write!(s, "{x:.1},{y:.1} ");
        }
        s.trim_end().to_string()
    }

    fn polygon(&self, b: &AgentBox, attrs: &str) -> String {
        format!(
            "<polygon points=\"{}\" {attrs}/>\n",
            self.points(&b.corners())
        )
    }
}

/// What is drawn of an inserted agent, whichever algorithm inserted it.
struct Inserted {
    /// Boxes at t = 0..=T.
    boxes: Vec<AgentBox>,
    /// Centres at t = 0..=T.
    motion: Vec<Vec2>,
    color: &'static str,
    slot: usize,
    replaced: Option<Agent>,
    /// The paper's waypoint or the official collision point.
    waypoint: Vec2,
}

fn inserted(outcome: &Outcome) -> Option<Inserted> {
    match outcome {
        Outcome::Inserted(i) => Some(Inserted {
            boxes: (0..i.agent.motion.len())
                .map(|t| i.agent.box_at(t))
                .collect(),
            motion: i.agent.motion.clone(),
            color: match i.agent.plan.role {
                Role::Threatening => "#e65100",
                Role::NonThreatening => "#2e7d32",
            },
            slot: i.slot,
            replaced: i.replaced,
            waypoint: i.agent.plan.waypoint,
        }),
        Outcome::Official(o) => Some(Inserted {
            boxes: o
                .plan
                .motion
                .iter()
                .map(|c| o.plan.car.box_at(*c))
                .collect(),
            motion: o.plan.motion.clone(),
            color: match o.plan.car.geometry {
                Geometry::RearSide => "#6a1b9a",
                Geometry::CloseCrossing => "#e65100",
                Geometry::FarCrossing => "#2e7d32",
            },
            slot: o.slot,
            replaced: o.replaced,
            waypoint: o.plan.car.collision_point,
        }),
        _ => None,
    }
}

fn bounds(original: &GtFrame, augmented: &AugmentedFrame) -> View {
    let mut pts: Vec<Vec2> = original.ego_traj.clone();
    pts.extend(&augmented.frame.ego_traj);
    if let Some(i) = inserted(&augmented.outcome) {
        pts.extend(&i.motion);
    }
    let (mut min, mut max) = (Vec2::new(-10.0, -6.0), Vec2::new(10.0, 14.0));
    for p in pts.iter().filter(|p| p.is_finite()) {
        min = Vec2::new(min.x.min(p.x), min.y.min(p.y));
        max = Vec2::new(max.x.max(p.x), max.y.max(p.y));
    }
    let (mut min, mut max) = (
        min - Vec2::new(MARGIN_M, MARGIN_M),
        max + Vec2::new(MARGIN_M, MARGIN_M),
    );
    let grow = |lo: &mut f32, hi: &mut f32, at_least: f32| {
        let extra = (at_least - (*hi - *lo)).max(0.0);
        *lo -= 0.5 * extra;
        *hi += 0.5 * extra;
    };
    grow(&mut min.x, &mut max.x, MIN_WIDTH_M);
    grow(&mut min.y, &mut max.y, MIN_HEIGHT_M);
    View { min, max }
}

/// A standalone SVG of one frame: `original` is the ground truth before augmentation.
pub fn render_svg(original: &GtFrame, augmented: &AugmentedFrame) -> String {
    render_panel(original, augmented, "official")
}

/// The figure of one frame as `aligndrive augment --figures` writes it: [`render_svg`], and
/// for an official insertion its 2 Hz branch ([`render_2hz_svg`]) beside it.
pub fn render_frame(original: &GtFrame, augmented: &AugmentedFrame) -> String {
    let main = render_svg(original, augmented);
    match render_2hz_svg(original, augmented) {
        Some(two) => compose_grid(&[main, two], 2),
        None => main,
    }
}

/// A standalone SVG of the official 2 Hz branch of one frame
/// ([`crate::official::two_hz`]): the 2 Hz ground truth (red), its 2 Hz car over the 2 Hz
/// horizon and the defensive 2 Hz target (blue). `None` unless the official algorithm inserted
/// a car.
pub fn render_2hz_svg(original: &GtFrame, augmented: &AugmentedFrame) -> Option<String> {
    let o = augmented.outcome.official()?;
    let t = &o.two_hz;
    let horizon = t.ego.len();
    let motion: Vec<Vec2> = t.car.motion().into_iter().take(horizon).collect();
    let frame_2hz = |ego_traj: Vec<Vec2>| GtFrame {
        ego_disp: ego_traj.windows(2).map(|w| w[0].dist(w[1])).collect(),
        ego_traj,
        ..original.clone()
    };
    let plan = crate::official::OfficialPlan {
        car: t.car.clone(),
        motion_2hz: motion.clone(),
        checked: motion.get(1..).unwrap_or(&[]).to_vec(),
        motion,
        proximity: t.targets.proximity.clone(),
        safe: t.targets.safe,
        stop: t.targets.stop.clone(),
        defensive: t.targets.defensive.clone(),
        aggressive: t.targets.aggressive.clone(),
        valid: o.plan.valid,
    };
    let aug = AugmentedFrame {
        frame: GtFrame {
            agents: augmented.frame.agents.clone(),
            ..frame_2hz(t.targets.defensive.traj.clone())
        },
        outcome: Outcome::Official(Box::new(crate::augment::OfficialInsertion {
            plan,
            ..o.clone()
        })),
    };
    Some(render_panel(
        &frame_2hz(t.ego.clone()),
        &aug,
        "official 2 Hz",
    ))
}

/// [`render_svg`] with the algorithm's name in the title.
fn render_panel(original: &GtFrame, augmented: &AugmentedFrame, algorithm: &str) -> String {
    let v = bounds(original, augmented);
    let w = (v.max.x - v.min.x) * SCALE;
    let h = TITLE_PX + (v.max.y - v.min.y) * SCALE + LEGEND_PX;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" \
         viewBox=\"0 0 {w:.1} {h:.1}\" font-family=\"sans-serif\" font-size=\"12\">"
    );
    s.push_str("<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n");
    // 5 m grid.
    let mut g = String::new();
    let mut x = (v.min.x / 5.0).ceil() * 5.0;
    while x <= v.max.x {
        let (px, y0) = v.px(Vec2::new(x, v.max.y));
        let (_, y1) = v.px(Vec2::new(x, v.min.y));
        let _ = writeln!(
            g,
            "<line x1=\"{px:.1}\" y1=\"{y0:.1}\" x2=\"{px:.1}\" y2=\"{y1:.1}\"/>"
        );
        x += 5.0;
    }
    let mut y = (v.min.y / 5.0).ceil() * 5.0;
    while y <= v.max.y {
        let (x0, py) = v.px(Vec2::new(v.min.x, y));
        let (x1, _) = v.px(Vec2::new(v.max.x, y));
        let _ = writeln!(
            g,
            "<line x1=\"{x0:.1}\" y1=\"{py:.1}\" x2=\"{x1:.1}\" y2=\"{py:.1}\"/>"
        );
        y += 5.0;
    }
    let _ = writeln!(s, "<g stroke=\"#eeeeee\" stroke-width=\"1\">\n{g}</g>");

    // Drive path, clipped to the view.
    let path: Vec<Vec2> = original
        .path()
        .into_iter()
        .filter(|p| v.contains(*p))
        .collect();
    let _ = writeln!(
        s,
        "<polyline class=\"drive-path\" points=\"{}\" fill=\"none\" stroke=\"#9e9e9e\" \
         stroke-width=\"{:.1}\" stroke-opacity=\"0.35\" stroke-linecap=\"round\"/>",
        v.points(&path),
        1.8 * SCALE
    );

    // Other agents (the augmented set, minus the inserted one).
    let inserted = inserted(&augmented.outcome);
    for (j, a) in augmented.frame.agents.iter().enumerate() {
        if !a.valid || inserted.as_ref().is_some_and(|i| i.slot == j) || !v.contains(a.bbox.center)
        {
            continue;
        }
        s.push_str(&v.polygon(
            &a.bbox,
            "class=\"agent\" fill=\"#cfd8dc\" stroke=\"#607d8b\" stroke-width=\"1\"",
        ));
    }
    if let Some(r) = inserted
        .as_ref()
        .and_then(|i| i.replaced)
        .filter(|r| v.contains(r.bbox.center))
    {
        s.push_str(&v.polygon(
            &r.bbox,
            "class=\"replaced\" fill=\"none\" stroke=\"#b0bec5\" stroke-width=\"1\" stroke-dasharray=\"1,3\"",
        ));
    }

    // Inserted agent: dashed boxes over time, fading in, and its centre line.
    if let Some(i) = &inserted {
        let color = i.color;
        let _ = writeln!(
            s,
            "<polyline points=\"{}\" fill=\"none\" stroke=\"{color}\" stroke-width=\"1\" \
             stroke-dasharray=\"2,3\"/>",
            v.points(&i.motion)
        );
        let last = i.motion.len().saturating_sub(1);
        let mut steps: Vec<usize> = (0..=last).step_by(AGENT_EVERY).collect();
        if steps.last() != Some(&last) {
            steps.push(last);
        }
        for &t in &steps {
            let opacity = 0.25 + 0.75 * (1.0 - t as f32 / last.max(1) as f32);
            s.push_str(&v.polygon(
                &i.boxes[t],
                &format!(
                    "class=\"inserted\" fill=\"{color}\" fill-opacity=\"0.08\" stroke=\"{color}\" \
                     stroke-opacity=\"{opacity:.2}\" stroke-width=\"1.5\" stroke-dasharray=\"5,3\""
                ),
            ));
        }
        let (x, y) = v.px(i.motion[0]);
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"{color}\">t=0</text>",
            x + 6.0,
            y - 6.0
        );
        let (x, y) = v.px(i.waypoint);
        let _ = writeln!(
            s,
            "<circle class=\"waypoint\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"4\" fill=\"none\" stroke=\"{color}\"/>"
        );
    }

    // Ego at t = 0.
    let ego = AgentBox {
        center: original.ego_traj.first().copied().unwrap_or(Vec2::ZERO),
        width: EGO_WIDTH,
        length: EGO_LENGTH,
        yaw: std::f32::consts::FRAC_PI_2,
    };
    s.push_str(&v.polygon(&ego, "class=\"ego\" fill=\"#263238\" fill-opacity=\"0.85\""));

    // Relabelled trajectory (blue line) under the original points (red).
    let _ = writeln!(
        s,
        "<polyline class=\"relabelled\" points=\"{}\" fill=\"none\" stroke=\"#1565c0\" \
         stroke-width=\"2.5\" stroke-linejoin=\"round\"/>",
        v.points(&augmented.frame.ego_traj)
    );
    for p in &augmented.frame.ego_traj {
        let (x, y) = v.px(*p);
        let _ = writeln!(
            s,
            "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"1.8\" fill=\"#1565c0\"/>"
        );
    }
    for p in &original.ego_traj {
        let (x, y) = v.px(*p);
        let _ = writeln!(
            s,
            "<circle class=\"original\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"3\" fill=\"#d32f2f\" fill-opacity=\"0.8\"/>"
        );
    }

    // Title and legend.
    let (head, detail) = match &augmented.outcome {
        Outcome::Inserted(i) => (
            match i.agent.plan.role {
                Role::Threatening => "threatening agent",
                Role::NonThreatening => "non-threatening agent",
            },
            format!(
                "{} · β={:.2} (paper {:.2}) · agent {:.1} m/s",
                augmented.outcome.name(),
                i.beta,
                i.beta_paper,
                i.agent.speed()
            ),
        ),
        Outcome::Official(o) => (
            o.plan.car.geometry.name(),
            format!(
                "{algorithm} · {} · min corner distance {:.1} m · safe travel {:.1} m · car {:.1} m/s",
                augmented.outcome.name(),
                o.plan.proximity.min_distance_m,
                o.plan.safe.distance_m,
                o.plan.car.speed_attr_mps
            ),
        ),
        other => ("no insertion", other.name().to_string()),
    };
    let _ = writeln!(
        s,
        "<text x=\"8\" y=\"18\" font-size=\"13\">frame {} · {head}</text>\n\
         <text x=\"8\" y=\"35\" font-size=\"11\" fill=\"#455a64\">{}</text>",
        original.frame_id,
        xml_escape(&detail)
    );
    let ly = h - 9.0;
    let _ = writeln!(
        s,
        "<g font-size=\"11\"><circle cx=\"12\" cy=\"{c:.1}\" r=\"3\" fill=\"#d32f2f\"/>\
         <text x=\"20\" y=\"{ly:.1}\">original</text>\
         <line x1=\"80\" y1=\"{c:.1}\" x2=\"98\" y2=\"{c:.1}\" stroke=\"#1565c0\" stroke-width=\"2.5\"/>\
         <text x=\"102\" y=\"{ly:.1}\">relabelled</text>\
         <rect x=\"172\" y=\"{r:.1}\" width=\"16\" height=\"9\" fill=\"none\" stroke=\"#e65100\" stroke-dasharray=\"4,2\"/>\
         <text x=\"192\" y=\"{ly:.1}\">inserted (every {AGENT_EVERY} steps)</text></g>",
        c = ly - 4.0,
        r = ly - 9.0,
    );
    s.push_str("</svg>\n");
    s
}

/// Lays standalone SVGs out on a grid with `cols` columns (row-major), like the paper's
/// figure (top row non-threatening, bottom row threatening).
pub fn compose_grid(panels: &[String], cols: usize) -> String {
    let cols = cols.max(1);
    let size = |svg: &str, attr: &str| -> f32 {
        let key = format!(" {attr}=\"");
        svg.find(&key)
            .and_then(|i| {
                let rest = &svg[i + key.len()..];
                rest[..rest.find('"')?].parse().ok()
            })
            .unwrap_or(0.0)
    };
    let cell_w = panels.iter().map(|p| size(p, "width")).fold(0.0, f32::max);
    let cell_h = panels.iter().map(|p| size(p, "height")).fold(0.0, f32::max);
    let rows = panels.len().div_ceil(cols);
    let (w, h) = (cell_w * cols as f32, cell_h * rows as f32);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    for (k, p) in panels.iter().enumerate() {
        let (x, y) = ((k % cols) as f32 * cell_w, (k / cols) as f32 * cell_h);
        // A nested <svg> placed with x/y keeps each panel's own coordinates.
        let inner = p.replacen("<svg ", &format!("<svg x=\"{x:.0}\" y=\"{y:.0}\" "), 1);
        s.push_str(&inner);
    }
    s.push_str("</svg>\n");
    s
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::augment_frame;
    use crate::config::AugmentConfig;
    use crate::synth::{SynthConfig, synth_frame};

    /// The first synthetic frame (of 100, moving egos) whose augmentation under `cfg` passes
    /// `pick`.
    fn first(
        cfg: &AugmentConfig,
        pick: impl Fn(&AugmentedFrame) -> bool,
    ) -> (GtFrame, AugmentedFrame) {
        let synth = SynthConfig {
            stationary_fraction: 0.0,
            ..SynthConfig::default()
        };
        (0..100)
            .map(|i| synth_frame(&synth, i))
            .find_map(|f| {
                let a = augment_frame(&f, cfg).unwrap();
                pick(&a).then_some((f, a))
            })
            .expect("some frame passes")
    }

    #[test]
    fn figure_shows_every_element() {
        let cfg = AugmentConfig {
            insert_probability: 1.0,
            threat_probability: 1.0,
            ..AugmentConfig::paper()
        };
        let (orig, aug) = first(&cfg, |a| a.outcome.insertion().is_some());
        let svg = render_svg(&orig, &aug);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("class=\"original\"").count(), 16);
        assert_eq!(svg.matches("class=\"relabelled\"").count(), 1);
        assert_eq!(svg.matches("class=\"inserted\"").count(), 6); // t = 0, 3, ..., 15
        assert!(svg.contains("stroke-dasharray=\"5,3\""));
        assert!(svg.contains("class=\"drive-path\""));
        assert!(!svg.contains("NaN"));
        let grid = compose_grid(&[svg.clone(), svg], 2);
        assert_eq!(grid.matches("<svg").count(), 3);
        assert!(
            render_2hz_svg(&orig, &aug).is_none(),
            "the paper has no 2 Hz branch"
        );
    }

    #[test]
    fn the_2hz_panel_shows_the_2hz_branch() {
        let cfg = AugmentConfig {
            insert_probability: 1.0,
            ..AugmentConfig::default()
        };
        let (orig, aug) = first(&cfg, |a| a.outcome.official().is_some());
        let svg = render_2hz_svg(&orig, &aug).unwrap();
        // Seven 2 Hz points, the car at t = 0, 3, 6.
        assert_eq!(svg.matches("class=\"original\"").count(), 7);
        assert_eq!(svg.matches("class=\"inserted\"").count(), 3);
        assert!(svg.contains("official 2 Hz ·") && !svg.contains("NaN"));
        assert_ne!(svg, render_svg(&orig, &aug));
        // The per-frame figure shows both branches side by side.
        let both = render_frame(&orig, &aug);
        assert_eq!(both.matches("<svg").count(), 3);
        assert!(both.contains("official ·") && both.contains("official 2 Hz ·"));
    }
}
