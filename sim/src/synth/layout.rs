//! Road layouts in a scene-local frame: the routes vehicles drive, the exit lanes that routes
//! share, the conflicts between intersection movements, the signal and the sidewalks.
//!
//! Right-hand traffic. Lane `k` of a direction is counted from the centre line (`k = 0` is the
//! innermost, fast/left-turn lane); its centre is `(k + 1/2) w` from the centre line.
//!
//! - Straight road: along x from `-half_len` to `+half_len`; eastbound lanes (heading +x) at
//!   `y < 0`, westbound at `y > 0`. One route per lane, each its own exit lane.
//! - Intersection: arm `a` (0 east, 1 north, 2 west, 3 south) points along `a * 90 deg` from
//!   the origin. The east-west road has `n_ew` lanes per direction, the north-south road
//!   `n_ns`. Each incoming lane carries exactly one movement (a dedicated turn lane or a
//!   through lane), so a route is: incoming lane -> connector -> exit lane, and vehicles on one
//!   incoming lane never diverge. Left turns use the innermost lane into the innermost exit
//!   lane, right turns the outermost into the outermost, through lanes keep their index.
//!   Stop lines are [`SETBACK`] metres outside the crossing road's edge. Connectors are
//!   straight, or tangent circular arcs.

use crate::geometry::{OrientedBox, Vec2};

use super::path::Path;

/// Metres between a stop line and the edge of the crossing road (room for a crosswalk and
/// for turning radii of about 7.5 m or more).
pub(crate) const SETBACK: f64 = 6.0;

/// A vehicle releases its intersection reservation once its rear is this far past the box.
pub(crate) const RELEASE_MARGIN: f64 = 1.0;

/// Longest and widest vehicle allowed on a route that turns (cars, vans and the ego) and on a
/// through route (trucks and buses too).
pub(crate) const TURN_MAX: (f64, f64) = (5.6, 2.1);
pub(crate) const THROUGH_MAX: (f64, f64) = (12.5, 2.6);

/// The road layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LayoutKind {
    /// A straight two-way multi-lane road.
    Straight,
    /// A signalised four-way intersection.
    Intersection,
}

impl LayoutKind {
    /// The `host` string written into the scene record.
    pub fn host(&self) -> &'static str {
        match self {
            LayoutKind::Straight => "synth-straight",
            LayoutKind::Intersection => "synth-junction",
        }
    }
}

/// What a route does at the intersection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Movement {
    Through,
    Left,
    Right,
}

/// The intersection part of a route.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Junction {
    /// Route arc length of the stop line: a front bumper must stay behind it without a
    /// reservation.
    pub stop_s: f64,
    /// Incoming arm (0 east .. 3 south); arms 0 and 2 share signal group 0, 1 and 3 group 1.
    pub arm: usize,
    pub movement: Movement,
    /// Routes whose reserved stretch can touch this one's.
    pub conflicts: Vec<usize>,
}

impl Junction {
    pub fn group(&self) -> usize {
        self.arm % 2
    }

    /// Left turns yield to the oncoming and crossing movements of the same green.
    pub fn minor(&self) -> bool {
        self.movement == Movement::Left
    }
}

/// One path a vehicle can drive from a map entry to a map exit.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Route {
    pub path: Path,
    pub junction: Option<Junction>,
    /// Index into [`Layout::exit_len`]; vehicles on one exit lane follow each other whatever
    /// route they came by.
    pub exit_lane: usize,
    /// Route arc length where the exit lane starts (the far edge of the intersection box; 0 on
    /// a straight road, where the whole route is its exit lane).
    pub exit_start: f64,
    /// Whether trucks and buses may use it.
    pub heavy_ok: bool,
}

impl Route {
    /// Where a vehicle of `length` must be (centre arc length) to release its reservation.
    pub fn release_s(&self, length: f64) -> f64 {
        self.exit_start + 0.5 * length + RELEASE_MARGIN
    }

    fn max_box(&self) -> (f64, f64) {
        if self.heavy_ok { THROUGH_MAX } else { TURN_MAX }
    }

    fn box_at(&self, s: f64, length: f64, width: f64) -> OrientedBox {
        let (p, yaw) = self.path.pose_at(s);
        OrientedBox::new(p, yaw, length, width)
    }
}

/// A straight sidewalk line; pedestrians walk along it at a lateral offset on its `normal`
/// side (away from the road).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Sidewalk {
    pub start: Vec2,
    pub dir: Vec2,
    pub normal: Vec2,
    pub len: f64,
}

/// A fixed-cycle two-group signal: group 0 gets green, amber, then all-red, then group 1 does
/// the same with its own green time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Signal {
    /// Green time of each group, seconds.
    pub green: [f64; 2],
    pub amber: f64,
    pub all_red: f64,
    /// Simulation time at which group 0's green starts.
    pub offset: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Light {
    Green,
    Amber,
    Red,
}

impl Signal {
    /// Length of group `g`'s phase (green, amber and all-red).
    pub fn phase(&self, group: usize) -> f64 {
        self.green[group % 2] + self.amber + self.all_red
    }

    pub fn cycle(&self) -> f64 {
        self.phase(0) + self.phase(1)
    }

    /// Simulation time at which group `g`'s phase starts (modulo the cycle).
    pub fn phase_start(&self, group: usize) -> f64 {
        if group.is_multiple_of(2) {
            self.offset
        } else {
            self.offset + self.phase(0)
        }
    }

    pub fn light(&self, group: usize, t: f64) -> Light {
        let g = group % 2;
        let tau = (t - self.phase_start(g)).rem_euclid(self.cycle());
        if tau < self.green[g] {
            Light::Green
        } else if tau < self.green[g] + self.amber {
            Light::Amber
        } else {
            Light::Red
        }
    }
}

/// A whole layout.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Layout {
    pub kind: LayoutKind,
    pub routes: Vec<Route>,
    /// Length of each exit lane (same for every route ending on it).
    pub exit_len: Vec<f64>,
    pub sidewalks: Vec<Sidewalk>,
    pub signal: Option<Signal>,
}

/// A straight road of `lanes` lanes per direction, `lane_width` wide, from x = -half_len to
/// +half_len. Routes `0..lanes` head +x (lane k = route k), routes `lanes..2 lanes` head -x.
pub(crate) fn straight(lanes: usize, lane_width: f64, half_len: f64) -> Layout {
    let mut routes = Vec::with_capacity(2 * lanes);
    for dir in [1.0, -1.0] {
        for k in 0..lanes {
            let y = -dir * (k as f64 + 0.5) * lane_width;
            let path = Path::line(Vec2::new(-dir * half_len, y), Vec2::new(dir * half_len, y));
            routes.push(Route {
                path,
                junction: None,
                exit_lane: routes.len(),
                exit_start: 0.0,
                heavy_ok: true,
            });
        }
    }
    let exit_len = routes.iter().map(|r| r.path.length()).collect();
    let edge = lanes as f64 * lane_width + 1.0;
    let sidewalks = [1.0, -1.0]
        .into_iter()
        .map(|side| Sidewalk {
            start: Vec2::new(-half_len, side * edge),
            dir: Vec2::new(1.0, 0.0),
            normal: Vec2::new(0.0, side),
            len: 2.0 * half_len,
        })
        .collect();
    Layout {
        kind: LayoutKind::Straight,
        routes,
        exit_len,
        sidewalks,
        signal: None,
    }
}

/// Geometry of the four-way intersection before routes are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Crossroads {
    pub n_ew: usize,
    pub n_ns: usize,
    pub lane_width: f64,
    /// Length of every arm from the centre.
    pub arm_len: f64,
}

impl Crossroads {
    /// Lanes per direction on arm `a`.
    pub fn lanes(&self, arm: usize) -> usize {
        if arm.is_multiple_of(2) {
            self.n_ew
        } else {
            self.n_ns
        }
    }

    /// Unit vector along arm `a`, pointing away from the centre, and its left normal.
    pub fn axes(arm: usize) -> (Vec2, Vec2) {
        let phi = arm as f64 * std::f64::consts::FRAC_PI_2;
        let (s, c) = phi.sin_cos();
        // Exact axes: cos(pi/2) is not exactly 0 in floating point.
        let u = Vec2::new(c.round(), s.round());
        (u, Vec2::new(-u.y, u.x))
    }

    /// Distance from the centre to arm `a`'s stop line (and to its exit lanes' start).
    pub fn stop_distance(&self, arm: usize) -> f64 {
        self.lanes(arm + 1) as f64 * self.lane_width + SETBACK
    }

    /// Half-width of arm `a`'s road.
    pub fn half_width(&self, arm: usize) -> f64 {
        self.lanes(arm) as f64 * self.lane_width
    }

    /// The arm and exit lane a movement from (arm, lane) leads to.
    pub fn target(&self, arm: usize, lane: usize, m: Movement) -> (usize, usize) {
        match m {
            Movement::Through => ((arm + 2) % 4, lane),
            Movement::Left => ((arm + 3) % 4, 0),
            Movement::Right => {
                let b = (arm + 1) % 4;
                (b, self.lanes(b) - 1)
            }
        }
    }

    /// The route of incoming lane `lane` of `arm` with movement `m`.
    fn route(&self, arm: usize, lane: usize, m: Movement) -> Route {
        let w = self.lane_width;
        let (ua, la) = Self::axes(arm);
        let off_in = la * ((lane as f64 + 0.5) * w);
        let (b, j) = self.target(arm, lane, m);
        let (ub, lb) = Self::axes(b);
        let off_out = -lb * ((j as f64 + 0.5) * w);
        let entry = ua * self.arm_len + off_in;
        let p0 = ua * self.stop_distance(arm) + off_in;
        let p1 = ub * self.stop_distance(b) + off_out;
        let exit = ub * self.arm_len + off_out;
        let mut path = Path::line(entry, p0);
        path.push_connector(p0, -ua, p1, ub);
        let exit_start = path.length();
        path.push_line(p1, exit);
        Route {
            path,
            junction: Some(Junction {
                stop_s: self.arm_len - self.stop_distance(arm),
                arm,
                movement: m,
                conflicts: Vec::new(),
            }),
            exit_lane: b * 4 + j,
            exit_start,
            heavy_ok: m == Movement::Through,
        }
    }

    /// The layout for the given movement of each incoming lane (`movements[arm][lane]`),
    /// with conflicts computed and a signal.
    pub fn build(&self, movements: &[Vec<Movement>; 4], signal: Signal) -> Layout {
        let mut routes = Vec::new();
        for (arm, lanes) in movements.iter().enumerate() {
            for (lane, &m) in lanes.iter().enumerate() {
                routes.push(self.route(arm, lane, m));
            }
        }
        let mut exit_len = vec![0.0; 16];
        for (b, len) in exit_len.iter_mut().enumerate() {
            *len = self.arm_len - self.stop_distance(b / 4);
        }
        let conflicts = conflict_matrix(&routes);
        for (r, list) in routes.iter_mut().zip(conflicts) {
            if let Some(j) = r.junction.as_mut() {
                j.conflicts = list;
            }
        }
        let mut sidewalks = Vec::new();
        for arm in 0..4 {
            let (u, l) = Self::axes(arm);
            let start = self.stop_distance(arm) + 1.5;
            for side in [1.0, -1.0] {
                sidewalks.push(Sidewalk {
                    start: u * start + l * (side * (self.half_width(arm) + 1.0)),
                    dir: u,
                    normal: l * side,
                    len: self.arm_len - start,
                });
            }
        }
        Layout {
            kind: LayoutKind::Intersection,
            routes,
            exit_len,
            sidewalks,
            signal: Some(signal),
        }
    }
}

/// Sample spacing (metres of arc length) of the swept boxes.
const SWEEP_STEP: f64 = 0.5;
/// Padding added around swept boxes on every side.
const SWEEP_PAD: f64 = 0.3;

/// The boxes a route's largest vehicle occupies while it may hold a reservation: from its front
/// at the stop line to one step past its release point, padded and lengthened by the sample
/// step so the samples cover the motion between them.
pub(crate) fn reserved_sweep(route: &Route) -> Vec<OrientedBox> {
    let Some(j) = &route.junction else {
        return Vec::new();
    };
    let (len, wid) = route.max_box();
    let from = j.stop_s - 0.5 * len;
    let to = route.release_s(len) + 1.5;
    sweep(route, from, to, (len, wid), SWEEP_PAD)
}

/// Boxes of size `size` along `route` from `from` to `to`, lengthened by the sample step and
/// padded by `pad` on every side.
pub(crate) fn sweep(
    route: &Route,
    from: f64,
    to: f64,
    size: (f64, f64),
    pad: f64,
) -> Vec<OrientedBox> {
    let (len, wid) = size;
    let n = ((to - from) / SWEEP_STEP).ceil().max(1.0) as usize;
    (0..=n)
        .map(|k| {
            let s = from + (to - from) * k as f64 / n as f64;
            route.box_at(s, len + SWEEP_STEP + 2.0 * pad, wid + 2.0 * pad)
        })
        .collect()
}

/// Whether any box of `a` meets any box of `b` (bounding-circle prefilter, then exact test).
pub(crate) fn sweeps_touch(a: &[OrientedBox], b: &[OrientedBox]) -> bool {
    a.iter().any(|x| {
        b.iter()
            .any(|y| crate::geometry::may_touch(x, y) && x.intersects(y))
    })
}

/// For every route, the other routes whose reserved sweeps touch its own.
fn conflict_matrix(routes: &[Route]) -> Vec<Vec<usize>> {
    let sweeps: Vec<Vec<OrientedBox>> = routes.iter().map(reserved_sweep).collect();
    let mut out = vec![Vec::new(); routes.len()];
    for i in 0..routes.len() {
        for k in i + 1..routes.len() {
            let merge = routes[i].exit_lane == routes[k].exit_lane;
            if merge || sweeps_touch(&sweeps[i], &sweeps[k]) {
                out[i].push(k);
                out[k].push(i);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all_movement_sets(c: &Crossroads) -> Vec<[Vec<Movement>; 4]> {
        // Every arm the same: (left lane, right lane) each turning or not.
        let mut out = Vec::new();
        for (left, right) in [(false, false), (true, false), (false, true), (true, true)] {
            let per_arm = |arm: usize| -> Vec<Movement> {
                let n = c.lanes(arm);
                (0..n)
                    .map(|k| {
                        if k == 0 && left {
                            Movement::Left
                        } else if k + 1 == n && right {
                            Movement::Right
                        } else {
                            Movement::Through
                        }
                    })
                    .collect()
            };
            out.push([per_arm(0), per_arm(1), per_arm(2), per_arm(3)]);
        }
        out
    }

    fn signal() -> Signal {
        Signal {
            green: [12.0, 12.0],
            amber: 3.0,
            all_red: 2.0,
            offset: 0.0,
        }
    }

    #[test]
    fn signal_cycles_through_both_groups() {
        let s = signal();
        assert_eq!(s.light(0, 0.5), Light::Green);
        assert_eq!(s.light(1, 0.5), Light::Red);
        assert_eq!(s.light(0, 13.0), Light::Amber);
        assert_eq!(s.light(0, 16.0), Light::Red);
        assert_eq!(s.light(1, 16.0), Light::Red);
        assert_eq!(s.light(1, 18.0), Light::Green);
        assert_eq!(s.light(0, 35.0), Light::Green);
        let uneven = Signal {
            green: [20.0, 8.0],
            ..s
        };
        assert_eq!(uneven.cycle(), 38.0);
        assert_eq!(uneven.light(0, 19.0), Light::Green);
        assert_eq!(uneven.light(1, 19.0), Light::Red);
        assert_eq!(uneven.light(1, 26.0), Light::Green);
        assert_eq!(uneven.light(1, 34.0), Light::Amber);
        assert_eq!(uneven.light(0, 38.5), Light::Green);
    }

    #[test]
    fn crossing_through_movements_conflict_and_parallel_ones_do_not() {
        let c = Crossroads {
            n_ew: 2,
            n_ns: 3,
            lane_width: 3.5,
            arm_len: 200.0,
        };
        let m = all_movement_sets(&c).remove(0);
        let layout = c.build(&m, signal());
        // Routes: arm 0 lanes 0,1 (routes 0,1), arm 1 lanes 0..3 (routes 2..5), ...
        let conflicts = |r: usize| -> Vec<usize> {
            layout.routes[r]
                .junction
                .as_ref()
                .map(|j| j.conflicts.clone())
                .unwrap_or_default()
        };
        // East-bound-to-west through lane 0 crosses every north-south through lane.
        for r in 2..5 {
            assert!(
                conflicts(0).contains(&r),
                "route 0 vs {r}: {:?}",
                conflicts(0)
            );
        }
        // It does not conflict with its neighbour lane or the opposite direction.
        assert!(!conflicts(0).contains(&1));
        for r in 5..7 {
            assert_eq!(layout.routes[r].junction.as_ref().map(|j| j.arm), Some(2));
            assert!(!conflicts(0).contains(&r), "route 0 vs opposite {r}");
        }
        // Each route ends at the far end of its target arm.
        for r in &layout.routes {
            let (end, _) = r.path.pose_at(r.path.length());
            assert!((end.norm() - 200.0).abs() < 4.0 * 3.5, "{end:?}");
        }
    }

    /// The safety argument of the reservation scheme needs: a vehicle outside its reserved
    /// stretch (waiting behind its stop line, or released onto its exit lane) never touches
    /// another route's reserved sweep, except a route merging onto the same exit lane, where
    /// car following takes over.
    #[test]
    fn waiting_and_released_vehicles_stay_clear_of_other_sweeps() {
        for (n_ew, n_ns) in [(1, 1), (2, 2), (2, 4), (3, 2), (4, 4), (1, 4)] {
            for lane_width in [3.3, 3.7] {
                let c = Crossroads {
                    n_ew,
                    n_ns,
                    lane_width,
                    arm_len: 150.0,
                };
                for m in all_movement_sets(&c) {
                    let layout = c.build(&m, signal());
                    let sweeps: Vec<_> = layout.routes.iter().map(reserved_sweep).collect();
                    for (i, r) in layout.routes.iter().enumerate() {
                        let size = r.max_box();
                        let len = size.0;
                        let stop = r.junction.as_ref().map_or(0.0, |j| j.stop_s);
                        // The real boxes (the sweeps they are tested against are padded).
                        let waiting = sweep(r, stop - 60.0, stop - 0.5 * len, size, 0.0);
                        let released = sweep(r, r.release_s(len), r.exit_start + 40.0, size, 0.0);
                        for (k, other) in layout.routes.iter().enumerate() {
                            if k == i {
                                continue;
                            }
                            let hit = waiting.iter().find_map(|x| {
                                sweeps[k]
                                    .iter()
                                    .find(|y| crate::geometry::may_touch(x, y) && x.intersects(y))
                                    .map(|y| (x.center, y.center, y.yaw))
                            });
                            assert!(
                                hit.is_none(),
                                "{n_ew}x{n_ns} w {lane_width}: waiting route {i} touches route {k}'s sweep: {hit:?} {:?} {:?}",
                                r.junction.as_ref().map(|j| j.movement),
                                other.junction.as_ref().map(|j| j.movement)
                            );
                            if other.exit_lane != r.exit_lane {
                                assert!(
                                    !sweeps_touch(&released, &sweeps[k]),
                                    "{n_ew}x{n_ns} w {lane_width}: released route {i} touches route {k}'s sweep"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn straight_road_lanes_are_right_hand() {
        let l = straight(3, 3.5, 100.0);
        assert_eq!(l.routes.len(), 6);
        let (p, yaw) = l.routes[0].path.pose_at(10.0);
        assert!(p.y < 0.0 && yaw.abs() < 1e-12);
        let (p, yaw) = l.routes[3].path.pose_at(10.0);
        assert!(p.y > 0.0 && (yaw.abs() - std::f64::consts::PI).abs() < 1e-12);
    }
}
