//! Panorama geometry of the Matterport3D simulator in its discretised mode: 36 views
//! (12 headings x 3 elevations, 30 degrees apart), heading conventions and angle features.
//!
//! Heading is measured clockwise from +y, so a point at offset (dx, dy) lies at heading
//! `atan2(dx, dy)`; elevation is `atan2(dz, horizontal distance)`. View index is
//! `heading_step + 12 * level`, level 0 looking 30 degrees down, 1 level, 2 up.

use std::f64::consts::{PI, TAU};

/// Number of discrete views in a panorama.
pub const NUM_VIEWS: usize = 36;
/// Number of heading steps per elevation level.
pub const HEADING_STEPS: usize = 12;
/// Angle between neighbouring views, in radians (30 degrees).
pub const VIEW_STEP: f64 = PI / 6.0;
/// Width of one angle feature block: `[sin h, cos h, sin e, cos e]`.
pub const ANGLE_BLOCK: usize = 4;

/// Wraps an angle into `[0, 2*pi)`.
pub fn wrap_positive(angle: f64) -> f64 {
    let a = angle.rem_euclid(TAU);
    if a >= TAU {
        0.0
    } else {
        a
    }
}

/// Wraps an angle into `(-pi, pi]`.
pub fn wrap_signed(angle: f64) -> f64 {
    let a = wrap_positive(angle);
    if a > PI {
        a - TAU
    } else {
        a
    }
}

/// Absolute heading of view `view` (0..36), in `[0, 2*pi)`.
pub fn view_heading(view: usize) -> f64 {
    (view % HEADING_STEPS) as f64 * VIEW_STEP
}

/// Elevation of view `view` (0..36): -30, 0 or +30 degrees.
pub fn view_elevation(view: usize) -> f64 {
    ((view / HEADING_STEPS) as f64 - 1.0) * VIEW_STEP
}

/// The heading step (0..12) nearest to `heading`.
pub fn heading_step(heading: f64) -> usize {
    let step = (wrap_positive(heading) / VIEW_STEP).round() as usize;
    step % HEADING_STEPS
}

/// The elevation level (0..3) nearest to `elevation`, clamped to the three levels.
pub fn elevation_level(elevation: f64) -> usize {
    ((elevation / VIEW_STEP).round() + 1.0).clamp(0.0, 2.0) as usize
}

/// The view index the simulator reports for an agent facing (`heading`, `elevation`).
pub fn view_index(heading: f64, elevation: f64) -> usize {
    heading_step(heading) + HEADING_STEPS * elevation_level(elevation)
}

/// Heading of the direction from `from` to `to` (clockwise from +y), in `[0, 2*pi)`.
pub fn heading_between(from: [f64; 3], to: [f64; 3]) -> f64 {
    wrap_positive((to[0] - from[0]).atan2(to[1] - from[1]))
}

/// Elevation of the direction from `from` to `to`.
pub fn elevation_between(from: [f64; 3], to: [f64; 3]) -> f64 {
    let dx = to[0] - from[0];
    let dy = to[1] - from[1];
    (to[2] - from[2]).atan2((dx * dx + dy * dy).sqrt())
}

/// Euclidean distance between two positions.
pub fn euclidean(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// The view (0..36) whose direction is closest to (`heading`, `elevation`) by
/// `sqrt(dh^2 + de^2)` with `dh` wrapped to `(-pi, pi]`; ties go to the lowest index,
/// as in HAMT/EnvDrop's candidate builder which scans views 0..36 keeping strict
/// improvements.
pub fn closest_view(heading: f64, elevation: f64) -> usize {
    let mut best = 0;
    let mut best_dist = f64::INFINITY;
    for view in 0..NUM_VIEWS {
        let dh = wrap_signed(heading - view_heading(view));
        let de = elevation - view_elevation(view);
        let dist = (dh * dh + de * de).sqrt();
        if dist < best_dist {
            best_dist = dist;
            best = view;
        }
    }
    best
}

/// Writes `repeat` copies of `[sin h, cos h, sin e, cos e]` into `out`.
pub fn write_angle_feature(heading: f64, elevation: f64, repeat: usize, out: &mut [f32]) {
    let block = [heading.sin() as f32, heading.cos() as f32, elevation.sin() as f32, elevation.cos() as f32];
    for chunk in out[..repeat * ANGLE_BLOCK].chunks_exact_mut(ANGLE_BLOCK) {
        chunk.copy_from_slice(&block);
    }
}

/// `repeat` copies of `[sin h, cos h, sin e, cos e]`.
pub fn angle_feature(heading: f64, elevation: f64, repeat: usize) -> Vec<f32> {
    let mut out = vec![0.0; repeat * ANGLE_BLOCK];
    write_angle_feature(heading, elevation, repeat, &mut out);
    out
}

/// Angle features of all 36 views relative to an agent whose heading is `agent_heading`:
/// heading relative to the agent, elevation relative to the horizon (HAMT's
/// `get_point_angle_feature`). Shape `[36, 4 * repeat]`, row-major.
pub fn view_angle_features(agent_heading: f64, repeat: usize) -> Vec<f32> {
    let width = ANGLE_BLOCK * repeat;
    let mut out = vec![0.0; NUM_VIEWS * width];
    for (view, row) in out.chunks_exact_mut(width).enumerate() {
        let rel = view_heading(view) - agent_heading;
        write_angle_feature(rel, view_elevation(view), repeat, row);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_index_layout() {
        assert_eq!(view_index(0.0, -VIEW_STEP), 0);
        assert_eq!(view_index(0.0, 0.0), 12);
        assert_eq!(view_index(VIEW_STEP * 11.0, VIEW_STEP), 35);
        assert_eq!(view_index(TAU - 0.01, 0.0), 12, "heading just below 2*pi rounds to step 0");
        for v in 0..NUM_VIEWS {
            assert_eq!(view_index(view_heading(v), view_elevation(v)), v);
            assert_eq!(closest_view(view_heading(v), view_elevation(v)), v);
        }
    }

    #[test]
    fn heading_is_clockwise_from_plus_y() {
        let o = [0.0, 0.0, 0.0];
        assert!((heading_between(o, [0.0, 1.0, 0.0]) - 0.0).abs() < 1e-12);
        assert!((heading_between(o, [1.0, 0.0, 0.0]) - PI / 2.0).abs() < 1e-12);
        assert!((heading_between(o, [0.0, -1.0, 0.0]) - PI).abs() < 1e-12);
        assert!((heading_between(o, [-1.0, 0.0, 0.0]) - 1.5 * PI).abs() < 1e-12);
        assert!((elevation_between(o, [1.0, 0.0, 1.0]) - PI / 4.0).abs() < 1e-12);
    }

    #[test]
    fn closest_view_picks_nearest_heading_and_level() {
        // 40 degrees right, 20 degrees up: heading step 1 (30 deg), level 2 (+30 deg).
        assert_eq!(closest_view(40f64.to_radians(), 20f64.to_radians()), 1 + 24);
        // 350 degrees, level: wraps to step 0.
        assert_eq!(closest_view(350f64.to_radians(), 0.0), 12);
        // 80 degrees down is still nearest the lowest level.
        assert_eq!(closest_view(0.0, -80f64.to_radians()), 0);
    }

    #[test]
    fn angle_features_repeat() {
        let f = angle_feature(PI / 2.0, 0.0, 2);
        assert_eq!(f.len(), 8);
        assert!((f[0] - 1.0).abs() < 1e-6 && f[1].abs() < 1e-6 && (f[3] - 1.0).abs() < 1e-6);
        assert_eq!(&f[0..4], &f[4..8]);
        let views = view_angle_features(0.0, 1);
        assert_eq!(views.len(), 36 * 4);
        // view 12 (heading 0, level) relative to heading 0: sin 0, cos 1, sin 0, cos 1
        assert_eq!(&views[48..52], &[0.0, 1.0, 0.0, 1.0]);
    }
}
