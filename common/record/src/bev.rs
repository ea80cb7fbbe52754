//! The bird's-eye picture of one frame ([`FrameScene`]) as SVG, and as PNG through `resvg`:
//! left, the ego frame from above (map lines, agents with headings and forecasts, the drive
//! paths shaded by score, the chosen path, the final waypoints); right, the chosen path's
//! longitudinal candidates as speed profiles (distance over time, collisions marked, the
//! selected one highlighted); below, the command sent.

use std::fmt::Write;

use crate::RecordError;
use crate::scene::FrameScene;

const W: f32 = 960.0;
const H: f32 = 640.0;
/// BEV panel: x in [-20, 20] m, y (forward) in [-10, 50] m, 10 px/m.
const BEV_PX: f32 = 10.0;
const BEV_X0: f32 = 20.0 + 200.0; // screen x of ego x = 0
const BEV_Y0: f32 = 20.0 + 500.0; // screen y of ego y = 0

fn bev(p: [f32; 2]) -> (f32, f32) {
    (BEV_X0 + p[0] * BEV_PX, BEV_Y0 - p[1] * BEV_PX)
}

fn polyline(out: &mut String, pts: &[[f32; 2]], style: &str) {
    if pts.len() < 2 {
        return;
    }
    let d: Vec<String> = pts
        .iter()
        .filter(|p| p[0].is_finite() && p[1].is_finite())
        .map(|p| {
            let (x, y) = bev(*p);
            format!("{x:.1},{y:.1}")
        })
        .collect();
    let _ = writeln!(
        out,
        r#"<polyline points="{}" fill="none" {style}/>"#,
        d.join(" ")
    );
}

/// The SVG document of `scene`.
pub fn to_svg(scene: &FrameScene) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="DejaVu Sans, sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r##"<rect width="{W}" height="{H}" fill="#16181d"/>"##);
    // BEV panel with a 10 m grid.
    let _ = writeln!(
        s,
        r##"<rect x="20" y="20" width="400" height="600" fill="#1f2229" stroke="#444"/>"##
    );
    for k in -1..=5 {
        let y = BEV_Y0 - k as f32 * 10.0 * BEV_PX;
        let _ = writeln!(
            s,
            r##"<line x1="20" y1="{y}" x2="420" y2="{y}" stroke="#2c3039"/><text x="24" y="{:.0}" fill="#667">{} m</text>"##,
            y - 3.0,
            k * 10
        );
    }
    for m in &scene.map {
        polyline(&mut s, &m.points, r##"stroke="#8a8fa0" stroke-width="2""##);
    }
    // Drive paths: opacity by score; the chosen one on top.
    for (k, (score, pts)) in scene.paths.iter().enumerate() {
        let a = 0.15 + 0.85 * score.clamp(0.0, 1.0);
        polyline(
            &mut s,
            pts,
            &format!(r##"stroke="#3fa0ff" stroke-opacity="{a:.2}" stroke-width="3""##),
        );
        if let Some(last) = pts.last() {
            let (x, y) = bev(*last);
            let _ = writeln!(
                s,
                r##"<text x="{:.0}" y="{:.0}" fill="#3fa0ff" fill-opacity="{a:.2}">{k}: {score:.2}</text>"##,
                x + 4.0,
                y
            );
        }
    }
    if let Some((_, pts)) = scene.paths.get(scene.chosen_path) {
        polyline(&mut s, pts, r##"stroke="#30e070" stroke-width="5""##);
    }
    polyline(
        &mut s,
        &scene.waypoints,
        r##"stroke="#ff40d0" stroke-width="2.5" stroke-dasharray="6 3""##,
    );
    for p in &scene.waypoints {
        let (x, y) = bev(*p);
        let _ = writeln!(
            s,
            r##"<circle cx="{x:.1}" cy="{y:.1}" r="2.5" fill="#ff40d0"/>"##
        );
    }
    // Agents: oriented boxes, heading tick, forecast, class/score.
    for a in &scene.agents {
        let (cx, cy) = bev([a.center[0], a.center[1]]);
        // Screen y points down: a heading of yaw (counter-clockwise in the ego frame) is a
        // rotation by -yaw on screen.
        let deg = -a.yaw.to_degrees();
        let (w, l) = (a.size[0] * BEV_PX, a.size[1] * BEV_PX);
        let _ = writeln!(
            s,
            r##"<g transform="translate({cx:.1},{cy:.1}) rotate({deg:.1})"><rect x="{:.1}" y="{:.1}" width="{l:.1}" height="{w:.1}" fill="#ff8000" fill-opacity="{:.2}" stroke="#ffb060"/><line x1="0" y1="0" x2="{:.1}" y2="0" stroke="#fff" stroke-width="1.5"/></g>"##,
            -l / 2.0,
            -w / 2.0,
            0.2 + 0.6 * a.score,
            l / 2.0 + 6.0
        );
        let mut f = vec![[a.center[0], a.center[1]]];
        f.extend_from_slice(&a.forecast);
        polyline(
            &mut s,
            &f,
            r##"stroke="#ffb060" stroke-width="1.2" stroke-dasharray="3 3""##,
        );
        let _ = writeln!(
            s,
            r##"<text x="{:.0}" y="{:.0}" fill="#ffb060" font-size="10">c{} {:.2}</text>"##,
            cx + 6.0,
            cy - 6.0,
            a.class,
            a.score
        );
    }
    // Ego.
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="18" height="40" fill="#30e070" fill-opacity="0.8"/>"##,
        BEV_X0 - 9.0,
        BEV_Y0 - 20.0
    );
    // Speed profiles panel.
    let (px, py, pw, ph) = (460.0f32, 20.0f32, 480.0f32, 480.0f32);
    let _ = writeln!(
        s,
        r##"<rect x="{px}" y="{py}" width="{pw}" height="{ph}" fill="#1f2229" stroke="#444"/>"##
    );
    let steps = scene
        .profiles
        .iter()
        .map(|p| p.distances.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let t_max = steps as f32 * scene.step_s;
    let d_max = scene
        .profiles
        .iter()
        .flat_map(|p| p.distances.iter().copied())
        .filter(|d| d.is_finite())
        .fold(1.0f32, f32::max)
        * 1.1;
    let to = |t: f32, d: f32| {
        (
            px + 40.0 + t / t_max * (pw - 60.0),
            py + ph - 30.0 - d / d_max * (ph - 60.0),
        )
    };
    let _ = writeln!(
        s,
        r##"<text x="{:.0}" y="{:.0}" fill="#ccc">time (s) →  {t_max:.1} s</text><text x="{:.0}" y="{:.0}" fill="#ccc">distance along the chosen path (m), max {d_max:.1}</text>"##,
        px + pw - 160.0,
        py + ph - 8.0,
        px + 8.0,
        py + 16.0
    );
    for (k, p) in scene.profiles.iter().enumerate() {
        let sel = k == scene.candidate;
        let color = if p.collides { "#ff4040" } else { "#3fa0ff" };
        let mut pts = vec![to(0.0, 0.0)];
        pts.extend(
            p.distances
                .iter()
                .enumerate()
                .map(|(i, d)| to((i + 1) as f32 * scene.step_s, d.max(0.0))),
        );
        let d: Vec<String> = pts.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
        let width = if sel { 4.0 } else { 1.5 };
        let dash = if p.collides {
            r#" stroke-dasharray="5 3""#
        } else {
            ""
        };
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{color}" stroke-width="{width}"{dash}/>"#,
            d.join(" ")
        );
        if let Some(i) = p.first_collision
            && let Some((x, y)) = pts.get(i + 1)
        {
            let _ = writeln!(
                s,
                r##"<path d="M{:.1},{:.1} l8,8 m0,-8 l-8,8" stroke="#ff4040" stroke-width="2"/>"##,
                x - 4.0,
                y - 4.0
            );
        }
        if let Some((x, y)) = pts.last() {
            let label = format!(
                "{k}{}{}",
                if sel { " selected" } else { "" },
                if p.collides { " collides" } else { "" }
            );
            let _ = writeln!(
                s,
                r#"<text x="{:.0}" y="{:.0}" fill="{color}" font-weight="{}">{label}</text>"#,
                x - 90.0,
                y - 4.0,
                if sel { "bold" } else { "normal" }
            );
        }
    }
    // Command line.
    let cmd = match scene.command {
        Some(c) => format!(
            "frame {}  path {}  candidate {}  command: steer {:+.2}  throttle {:.2}  brake {:.2}  accel {:+.2} m/s²  target {:.1} m/s  (mode {})",
            scene.frame_id,
            scene.chosen_path,
            scene.candidate,
            c[0],
            c[1],
            c[2],
            c[3],
            c[4],
            scene.command_mode
        ),
        None => format!(
            "frame {}  path {}  candidate {}  (no command recorded)",
            scene.frame_id, scene.chosen_path, scene.candidate
        ),
    };
    let _ = writeln!(
        s,
        r##"<text x="460" y="530" fill="#eee" font-size="13">{cmd}</text>"##
    );
    let _ = writeln!(
        s,
        r##"<text x="460" y="555" fill="#999" font-size="11">ego speed {:.2} m/s · {} agents · {} map lines · blue: drive paths by score, green: chosen path, magenta: final waypoints</text>"##,
        scene.ego[3],
        scene.agents.len(),
        scene.map.len()
    );
    s.push_str("</svg>\n");
    s
}

/// Rasterises an SVG document to PNG bytes.
pub fn to_png(svg: &str) -> Result<Vec<u8>, RecordError> {
    let mut opt = resvg::usvg::Options::default();
    opt.fontdb_mut().load_system_fonts();
    let tree =
        resvg::usvg::Tree::from_str(svg, &opt).map_err(|e| RecordError::Render(e.to_string()))?;
    let size = tree.size().to_int_size();
    let mut pix = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| RecordError::Render("empty picture".into()))?;
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::default(),
        &mut pix.as_mut(),
    );
    pix.encode_png()
        .map_err(|e| RecordError::Render(e.to_string()))
}
