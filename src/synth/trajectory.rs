//! The rig's drive: along street A (east), a stop, then a left turn into
//! street B (north). Speed varies; time is integer nanoseconds from the
//! start of the log.

use glam::{DQuat, DVec3};

use super::scene::B_X;
use crate::geometry::pose::Se3;

/// LiDAR height above the road.
pub const LIDAR_HEIGHT: f64 = 1.9;
/// Distance driven along street A before the turn begins.
const TURN_START_S: f64 = 7.0;
/// Length of the turn. Heading follows a smoothstep of the distance, so the
/// yaw rate ramps up and down as a steered vehicle's does (an instant jump to
/// a circular arc would be a physically impossible yaw acceleration).
const TURN_LENGTH: f64 = 16.0;
const TURN_STEPS: usize = 1600;

/// Piecewise-linear speed (m/s): cruise, brake to a stop, wait, accelerate, cruise.
const PROFILE: [(f64, f64, f64); 5] = [
    // (segment end time s, speed at start, speed at end)
    (0.6, 5.0, 5.0),
    (1.6, 5.0, 0.0),
    (2.6, 0.0, 0.0),
    (3.6, 0.0, 6.0),
    (f64::INFINITY, 6.0, 6.0),
];

/// The time interval during which the rig stands still.
pub const STOP_SECONDS: (f64, f64) = (1.6, 2.6);

/// Distance travelled after `t` seconds.
pub fn distance(t: f64) -> f64 {
    let mut s = 0.0;
    let mut start = 0.0;
    for &(end, v0, v1) in &PROFILE {
        let span = end - start;
        if t <= end {
            let dt = t - start;
            let a = if span.is_finite() && span > 0.0 {
                (v1 - v0) / span
            } else {
                0.0
            };
            return s + v0 * dt + 0.5 * a * dt * dt;
        }
        s += 0.5 * (v0 + v1) * span;
        start = end;
    }
    s
}

fn turn_heading(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    std::f64::consts::FRAC_PI_2 * u * u * (3.0 - 2.0 * u)
}

/// (x, y) offsets along the turn, integrated once (trapezoid, fixed steps).
fn turn_table() -> &'static [(f64, f64)] {
    static TABLE: std::sync::OnceLock<Vec<(f64, f64)>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let ds = TURN_LENGTH / TURN_STEPS as f64;
        let mut out = Vec::with_capacity(TURN_STEPS + 1);
        let (mut x, mut y) = (0.0, 0.0);
        out.push((x, y));
        for i in 0..TURN_STEPS {
            let (h0, h1) = (
                turn_heading(i as f64 / TURN_STEPS as f64),
                turn_heading((i + 1) as f64 / TURN_STEPS as f64),
            );
            x += 0.5 * (h0.cos() + h1.cos()) * ds;
            y += 0.5 * (h0.sin() + h1.sin()) * ds;
            out.push((x, y));
        }
        out
    })
}

/// Position (x, y) and heading (yaw about +z) after `s` metres of path:
/// east along street A, a left turn, north along street B's centre line.
pub fn path(s: f64) -> (f64, f64, f64) {
    let table = turn_table();
    let (turn_dx, turn_dy) = table[TURN_STEPS];
    let x0 = B_X - turn_dx - TURN_START_S;
    if s <= TURN_START_S {
        return (x0 + s, 0.0, 0.0);
    }
    if s <= TURN_START_S + TURN_LENGTH {
        let f = (s - TURN_START_S) / TURN_LENGTH * TURN_STEPS as f64;
        let i = (f.floor() as usize).min(TURN_STEPS - 1);
        let w = f - i as f64;
        let (xa, ya) = table[i];
        let (xb, yb) = table[i + 1];
        let (x, y) = (xa + (xb - xa) * w, ya + (yb - ya) * w);
        return (
            x0 + TURN_START_S + x,
            y,
            turn_heading(f / TURN_STEPS as f64),
        );
    }
    (
        B_X,
        turn_dy + (s - TURN_START_S - TURN_LENGTH),
        std::f64::consts::FRAC_PI_2,
    )
}

/// `T_world_lidar` at time `t_ns` (ns from the log start): the rig frame is
/// the LiDAR frame (x forward, y left, z up). A small pitch/roll sway makes
/// the motion six-dimensional.
pub fn rig_pose(t_ns: i64) -> Se3 {
    let t = t_ns as f64 * 1e-9;
    let (x, y, yaw) = path(distance(t));
    swaying(t, x, y, yaw)
}

/// `T_world_lidar` of the tunnel drive: the same speed profile (and stop)
/// and sway as [`rig_pose`], straight along +x from the origin.
pub fn tunnel_pose(t_ns: i64) -> Se3 {
    let t = t_ns as f64 * 1e-9;
    swaying(t, distance(t), 0.0, 0.0)
}

/// The pose at (x, y, yaw) at time `t` s, with the sway while moving.
fn swaying(t: f64, x: f64, y: f64, yaw: f64) -> Se3 {
    let moving = distance(t + 0.05) - distance(t - 0.05).max(0.0) > 1e-6;
    let sway = if moving { 1.0 } else { 0.0 };
    let pitch = sway * 0.004 * (t * 7.3).sin();
    let roll = sway * 0.003 * (t * 5.1 + 0.7).sin();
    let bump = sway * 0.01 * (t * 9.7).sin();
    let q =
        DQuat::from_rotation_z(yaw) * DQuat::from_rotation_y(pitch) * DQuat::from_rotation_x(roll);
    Se3::new(q, DVec3::new(x, y, LIDAR_HEIGHT + bump))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_drive_stops_then_turns_left() {
        let d = |t: f64| distance(t);
        assert!(d(0.5) > 2.0);
        assert!((d(2.5) - d(1.7)).abs() < 1e-12, "moves during the stop");
        assert!(d(5.0) > d(3.0) + 10.0);
        let (_, _, yaw_start) = path(0.0);
        let (x, y, yaw_end) = path(d(6.0));
        assert_eq!(yaw_start, 0.0);
        assert!(yaw_end > 1.2, "the turn is not made: yaw {yaw_end}");
        assert!(x > 40.0 && y > 0.0);
        let (x_end, _, _) = path(TURN_START_S + TURN_LENGTH + 5.0);
        assert!(
            (x_end - B_X).abs() < 1e-9,
            "the turn must end on street B's centre line"
        );
        // Continuity of the path at the segment joints.
        for s in [TURN_START_S, TURN_START_S + TURN_LENGTH] {
            let (a, b, _) = path(s - 1e-9);
            let (c, e, _) = path(s + 1e-9);
            assert!((a - c).abs() < 1e-6 && (b - e).abs() < 1e-6);
        }
    }
}
