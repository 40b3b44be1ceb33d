//! The vehicle simulation: IDM car following along routes, intersection reservations under a
//! fixed-cycle signal, spawning at the road ends and leaving at the far ends.
//!
//! Safety does not rest on the IDM alone. Each step:
//! 1. vehicles are indexed per route (before the intersection box) and per exit lane (after
//!    it), so every vehicle's leader is the next vehicle ahead on its own path, whichever route
//!    that leader came by;
//! 2. at each intersection approach only the front-most vehicle without a reservation may take
//!    one, when it is close to its stop line, its light allows it, no route in conflict holds a
//!    reservation, (left turns only) no conflicting oncoming or crossing vehicle with a green is
//!    less than [`GAP_TIME`] from its stop line, and the exit lane has room; otherwise its stop
//!    line is a stationary IDM obstacle. Reservations are taken one at a time in route order,
//!    so two conflicting routes can never hold one together;
//! 3. vehicles move in order from the front of each exit lane backwards, and a move is clamped
//!    so that a vehicle never comes closer than [`HARD_GAP`] to its leader's new position and
//!    never crosses its stop line without a reservation. The IDM keeps the clamp idle in normal
//!    traffic; the simulator counts the times it acts.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::agents::Kind;
use super::idm::Idm;
use super::layout::{Layout, Light};
use crate::DT;
use crate::zarr::records::NUM_LABELS;

/// Minimum bumper-to-bumper distance (metres) enforced along a path, whatever the IDM says.
pub const HARD_GAP: f64 = 1.0;
/// A left-turner needs conflicting vehicles with a green to be at least this many seconds
/// from their stop line.
pub const GAP_TIME: f64 = 5.0;
/// Deceleration (m/s^2) below which a driver facing amber would rather stop than go.
const AMBER_DECEL: f64 = 3.0;

/// One simulated vehicle (the ego included).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Vehicle {
    /// Unique per scene, in spawn order.
    pub id: u32,
    pub route: usize,
    /// Centre arc length along the route, metres.
    pub s: f64,
    /// Speed along the route, m/s.
    pub v: f64,
    /// (length, width, height), metres.
    pub extent: [f64; 3],
    /// `None` for the ego.
    pub kind: Option<Kind>,
    pub driver: Idm,
    pub reserved: bool,
    pub labels: [f32; NUM_LABELS],
}

impl Vehicle {
    pub fn length(&self) -> f64 {
        self.extent[0]
    }

    pub fn is_ego(&self) -> bool {
        self.kind.is_none()
    }
}

/// The vehicles of one scene and the state of the intersection.
#[derive(Debug)]
pub(crate) struct Traffic<'a> {
    layout: &'a Layout,
    pub vehicles: Vec<Vehicle>,
    next_id: u32,
    /// Per route: simulation time of the next arrival, and the vehicle waiting to enter.
    next_arrival: Vec<f64>,
    pending: Vec<Option<Vehicle>>,
    /// Per route: how many of its vehicles hold a reservation.
    reserved: Vec<u32>,
    /// Simulation time, seconds.
    pub t: f64,
    /// Per route: vehicles per metre of lane, for the initial placement and (times the flow
    /// speed) the arrival rate.
    density: Vec<f64>,
    /// Mean desired speed of the traffic, m/s.
    flow_speed: f64,
    /// Times a move had to be clamped (an IDM emergency); should stay 0 in settled traffic.
    pub clamps: u64,
    // Per-step index: vehicles before the box per route, after it per exit lane, sorted by
    // position, and each vehicle's rank in its list.
    pre: Vec<Vec<usize>>,
    exit: Vec<Vec<usize>>,
    rank: Vec<usize>,
}

impl<'a> Traffic<'a> {
    pub fn new(layout: &'a Layout, density: Vec<f64>, flow_speed: f64) -> Self {
        let n = layout.routes.len();
        Self {
            layout,
            vehicles: Vec::new(),
            next_id: 0,
            next_arrival: vec![0.0; n],
            pending: vec![None; n],
            reserved: vec![0; n],
            t: 0.0,
            density,
            flow_speed,
            clamps: 0,
            pre: vec![Vec::new(); n],
            exit: vec![Vec::new(); layout.exit_len.len()],
            rank: Vec::new(),
        }
    }

    /// A new vehicle of the given class for `route` (not yet placed).
    pub fn draw_vehicle(&mut self, rng: &mut ChaCha8Rng, route: usize) -> Vehicle {
        let kind = Kind::draw_vehicle(rng, self.layout.routes[route].heavy_ok);
        let extent = kind.draw_extent(rng);
        let driver = kind.draw_driver(rng, self.flow_speed);
        let labels = kind.draw_labels(rng);
        Vehicle {
            id: 0,
            route,
            s: 0.0,
            v: driver.v0,
            extent,
            kind: Some(kind),
            driver,
            reserved: false,
            labels,
        }
    }

    /// Adds a vehicle, giving it the next id.
    pub fn push(&mut self, mut v: Vehicle) -> u32 {
        v.id = self.next_id;
        self.next_id += 1;
        let id = v.id;
        self.vehicles.push(v);
        id
    }

    /// Fills the map with traffic at the configured density, leaving room around vehicles
    /// already present (the ego), then caps speeds to what each gap allows and schedules the
    /// first arrivals.
    pub fn populate(&mut self, rng: &mut ChaCha8Rng) {
        let layout = self.layout;
        let mut stretches: Vec<(usize, f64, f64)> = Vec::new();
        for (r, route) in layout.routes.iter().enumerate() {
            match &route.junction {
                Some(j) => stretches.push((r, 0.0, j.stop_s - 15.0)),
                None => stretches.push((r, 0.0, route.path.length())),
            }
        }
        for lane in 0..layout.exit_len.len() {
            if let Some(r) = layout
                .routes
                .iter()
                .position(|x| x.exit_lane == lane && x.junction.is_some())
            {
                let route = &layout.routes[r];
                stretches.push((r, route.exit_start + 15.0, route.path.length()));
            }
        }
        for (r, from, to) in stretches {
            let density = self.density.get(r).copied().unwrap_or(0.0);
            if density <= 0.0 {
                continue;
            }
            let mean_spacing = 1.0 / density;
            let mut front = to - rng.random_range(0.0..mean_spacing.min(200.0));
            loop {
                let mut v = self.draw_vehicle(rng, r);
                let len = v.length();
                let centre = front - 0.5 * len;
                if centre - 0.5 * len < from {
                    break;
                }
                let clear = self
                    .vehicles
                    .iter()
                    .all(|o| o.route != r || (o.s - centre).abs() > 0.5 * (o.length() + len) + 6.0);
                if clear {
                    v.s = centre;
                    self.push(v);
                }
                let gap = (mean_spacing - 4.8).max(0.0);
                let g: f64 = 3.0 + gap * -(1.0 - rng.random::<f64>()).ln();
                front = centre - 0.5 * len - g;
            }
        }
        self.cap_initial_speeds();
        for r in 0..layout.routes.len() {
            self.next_arrival[r] = self.arrival_gap(rng, r);
        }
    }

    fn cap_initial_speeds(&mut self) {
        self.index();
        let leaders: Vec<Option<usize>> = (0..self.vehicles.len())
            .map(|i| self.leader_of(i))
            .collect();
        for i in self.front_to_back() {
            let Some(l) = leaders[i] else { continue };
            let gap = self.gap(i, l);
            let vl = self.vehicles[l].v;
            let me = &mut self.vehicles[i];
            me.v = me.v.min(me.driver.equilibrium_speed(gap)).min(vl + 2.0);
        }
    }

    /// Seconds to the next arrival on one lane (exponential, rate density x flow speed).
    fn arrival_gap(&self, rng: &mut ChaCha8Rng, route: usize) -> f64 {
        let rate = self.density.get(route).copied().unwrap_or(0.0) * self.flow_speed;
        if rate <= 0.0 {
            return f64::INFINITY;
        }
        -(1.0 - rng.random::<f64>()).ln() / rate
    }

    fn index(&mut self) {
        let layout = self.layout;
        for l in self.pre.iter_mut().chain(self.exit.iter_mut()) {
            l.clear();
        }
        for (i, v) in self.vehicles.iter().enumerate() {
            let route = &layout.routes[v.route];
            if v.s < route.exit_start {
                self.pre[v.route].push(i);
            } else {
                self.exit[route.exit_lane].push(i);
            }
        }
        let veh = &self.vehicles;
        let key = |i: usize| veh[i].s - layout.routes[veh[i].route].exit_start;
        for l in self.pre.iter_mut().chain(self.exit.iter_mut()) {
            l.sort_by(|&a, &b| key(a).total_cmp(&key(b)));
        }
        self.rank.clear();
        self.rank.resize(veh.len(), 0);
        for l in self.pre.iter().chain(self.exit.iter()) {
            for (k, &i) in l.iter().enumerate() {
                self.rank[i] = k;
            }
        }
    }

    /// The next vehicle ahead on `i`'s path.
    fn leader_of(&self, i: usize) -> Option<usize> {
        let v = &self.vehicles[i];
        let route = &self.layout.routes[v.route];
        let k = self.rank[i];
        if v.s < route.exit_start {
            let list = &self.pre[v.route];
            list.get(k + 1)
                .or_else(|| self.exit[route.exit_lane].first())
                .copied()
        } else {
            self.exit[route.exit_lane].get(k + 1).copied()
        }
    }

    /// Vehicle `j`'s centre in `i`'s route coordinates (valid for `i`'s leaders).
    fn position_in(&self, j: usize, s_j: f64, i: usize) -> f64 {
        let routes = &self.layout.routes;
        s_j - routes[self.vehicles[j].route].exit_start + routes[self.vehicles[i].route].exit_start
    }

    /// Bumper-to-bumper gap from `i` to its leader `l`.
    fn gap(&self, i: usize, l: usize) -> f64 {
        let (a, b) = (&self.vehicles[i], &self.vehicles[l]);
        self.position_in(l, b.s, i) - a.s - 0.5 * (a.length() + b.length())
    }

    /// Vehicle indices sorted by remaining distance to the end of their exit lane, so every
    /// leader comes before its followers.
    fn front_to_back(&self) -> Vec<usize> {
        let layout = self.layout;
        let remaining = |v: &Vehicle| {
            let r = &layout.routes[v.route];
            layout.exit_len[r.exit_lane] - (v.s - r.exit_start)
        };
        let mut order: Vec<usize> = (0..self.vehicles.len()).collect();
        order.sort_by(|&a, &b| {
            remaining(&self.vehicles[a]).total_cmp(&remaining(&self.vehicles[b]))
        });
        order
    }

    /// The front-most vehicle of `route` still waiting for a reservation.
    fn first_waiting(&self, route: usize) -> Option<usize> {
        self.pre[route]
            .iter()
            .rev()
            .copied()
            .find(|&i| !self.vehicles[i].reserved)
    }

    /// Whether vehicle `i`, the first waiting on its route, may enter the intersection now.
    fn may_enter(&self, i: usize, leader: Option<usize>, waiting: &[Option<usize>]) -> bool {
        let layout = self.layout;
        let v = &self.vehicles[i];
        let route = &layout.routes[v.route];
        let (Some(j), Some(signal)) = (&route.junction, &layout.signal) else {
            return true;
        };
        let d = j.stop_s - (v.s + 0.5 * v.length());
        match signal.light(j.group(), self.t) {
            Light::Green => {}
            Light::Amber => {
                let cannot_stop = d < v.v * v.v / (2.0 * AMBER_DECEL);
                let at_line = v.v < 0.5 && d < 3.0;
                if !(cannot_stop || at_line) {
                    return false;
                }
            }
            Light::Red => return false,
        }
        if j.conflicts.iter().any(|&c| self.reserved[c] > 0) {
            return false;
        }
        if j.minor() {
            for &c in &j.conflicts {
                let Some(cj) = &layout.routes[c].junction else {
                    continue;
                };
                if cj.minor() || signal.light(cj.group(), self.t) == Light::Red {
                    continue;
                }
                if let Some(k) = waiting[c] {
                    let o = &self.vehicles[k];
                    let dk = cj.stop_s - (o.s + 0.5 * o.length());
                    if dk / o.v.max(2.0) < GAP_TIME {
                        return false;
                    }
                }
            }
        }
        if let Some(l) = leader {
            let o = &self.vehicles[l];
            let rear = self.position_in(l, o.s, i) - 0.5 * o.length();
            if o.v < 2.0 && rear < route.exit_start + v.length() + 2.0 {
                return false;
            }
        }
        true
    }

    /// Advances everything by one 0.1 s step.
    pub fn step(&mut self, rng: &mut ChaCha8Rng) {
        let layout = self.layout;
        self.index();
        let n = self.vehicles.len();
        let leaders: Vec<Option<usize>> = (0..n).map(|i| self.leader_of(i)).collect();

        // Reservations, one route at a time.
        let waiting: Vec<Option<usize>> = (0..layout.routes.len())
            .map(|r| self.first_waiting(r))
            .collect();
        let mut blocked = vec![false; n];
        for (r, route) in layout.routes.iter().enumerate() {
            let Some(j) = &route.junction else { continue };
            for &i in &self.pre[r] {
                blocked[i] = !self.vehicles[i].reserved;
            }
            let Some(i) = waiting[r] else { continue };
            if self.may_enter(i, leaders[i], &waiting) {
                blocked[i] = false;
                let v = &self.vehicles[i];
                let d = j.stop_s - (v.s + 0.5 * v.length());
                let commit = v.v * v.v / (2.0 * 2.5) + 0.5 * v.v + 3.0;
                if d <= commit {
                    self.vehicles[i].reserved = true;
                    self.reserved[r] += 1;
                }
            }
        }

        // IDM accelerations.
        let accel: Vec<f64> = (0..n)
            .map(|i| {
                let v = &self.vehicles[i];
                let lead = leaders[i].map(|l| (self.gap(i, l), self.vehicles[l].v));
                let mut a = v.driver.accel(v.v, lead);
                if let (true, Some(j)) = (blocked[i], &layout.routes[v.route].junction) {
                    let d = j.stop_s - 0.5 - (v.s + 0.5 * v.length());
                    a = a.min(v.driver.accel(v.v, Some((d, 0.0))));
                }
                a
            })
            .collect();

        // Moves, leaders first, with the safety clamps.
        let mut new_s: Vec<f64> = self.vehicles.iter().map(|v| v.s).collect();
        let mut new_v: Vec<f64> = self.vehicles.iter().map(|v| v.v).collect();
        for i in self.front_to_back() {
            let v = &self.vehicles[i];
            let (s, speed, a) = (v.s, v.v, accel[i]);
            let mut vn = speed + a * DT;
            let mut sn = if vn < 0.0 {
                vn = 0.0;
                s - speed * speed / (2.0 * a)
            } else {
                s + 0.5 * (speed + vn) * DT
            };
            if let Some(l) = leaders[i] {
                let lead_pos = self.position_in(l, new_s[l], i);
                let max = lead_pos - 0.5 * (v.length() + self.vehicles[l].length()) - HARD_GAP;
                if sn > max {
                    sn = max.max(s);
                    vn = vn.min(new_v[l]);
                    self.clamps += 1;
                }
            }
            let route = &layout.routes[v.route];
            if let (Some(j), false) = (&route.junction, v.reserved)
                && s < route.exit_start
            {
                let max = j.stop_s - 0.5 * v.length() - 0.2;
                if sn > max {
                    sn = max.max(s);
                    vn = 0.0;
                    self.clamps += 1;
                }
            }
            new_s[i] = sn;
            new_v[i] = vn;
        }
        for (k, v) in self.vehicles.iter_mut().enumerate() {
            v.s = new_s[k];
            v.v = new_v[k];
            if v.reserved && v.s >= layout.routes[v.route].release_s(v.length()) {
                v.reserved = false;
                self.reserved[v.route] -= 1;
            }
        }
        self.t += DT;
        self.spawn(rng);
        self.vehicles.retain(|v| {
            v.is_ego() || v.s - 0.5 * v.length() <= layout.routes[v.route].path.length()
        });
    }

    /// New arrivals at the start of each route, when their time has come and there is room.
    /// Uses the index of this step (positions have moved, order has not).
    fn spawn(&mut self, rng: &mut ChaCha8Rng) {
        let layout = self.layout;
        for r in 0..layout.routes.len() {
            if self.t < self.next_arrival[r] {
                continue;
            }
            if self.pending[r].is_none() {
                let v = self.draw_vehicle(rng, r);
                self.pending[r] = Some(v);
            }
            let route = &layout.routes[r];
            let last = if route.exit_start > 0.0 {
                self.pre[r].first()
            } else {
                self.exit[route.exit_lane].first()
            }
            .copied();
            let Some(mut v) = self.pending[r].take() else {
                continue;
            };
            v.s = 0.0;
            let room = match last {
                None => true,
                Some(l) => {
                    let o = &self.vehicles[l];
                    let gap = o.s - 0.5 * (o.length() + v.length());
                    let need = v.driver.s0 + 2.0 + v.driver.t_headway * o.v.min(v.driver.v0);
                    if gap >= need {
                        v.v = v
                            .driver
                            .v0
                            .min(v.driver.equilibrium_speed(gap))
                            .min(o.v + 1.0);
                        true
                    } else {
                        false
                    }
                }
            };
            if room {
                self.push(v);
                let gap = self.arrival_gap(rng, r);
                self.next_arrival[r] += gap;
            } else {
                self.pending[r] = Some(v);
            }
        }
    }
}
