//! Tests of the render module: pixels at known places of a hand-built scene, file formats,
//! option checks, and a frame of the real Lyft sample.

use std::collections::BTreeMap;

use tiny_skia::Pixmap;

use super::*;
use crate::TrackId;
use crate::geometry::{Pose2, Vec2};
use crate::rollout::{Instance, LogReplay, ScriptedEgo, StepView, TrafficModel, unroll};
use crate::scene::{AgentClass, AgentState, LoggedFrame};

pub(super) const CONTROLLED_ID: TrackId = TrackId(1);
const REPLAYED_ID: TrackId = TrackId(2);
const PEDESTRIAN_ID: TrackId = TrackId(3);

/// Moves its one agent 1 m along +x per step.
pub(super) struct Push(pub(super) [TrackId; 1]);

impl TrafficModel for Push {
    fn controlled(&self) -> &[TrackId] {
        &self.0
    }

    fn step(&mut self, _view: &StepView<'_>, current: &[AgentState], next: &mut [AgentState]) {
        next[0] = current[0];
        next[0].position.x += 1.0;
    }
}

pub(super) fn agent(
    id: TrackId,
    x: f64,
    y: f64,
    class: AgentClass,
    length: f64,
    width: f64,
) -> AgentState {
    AgentState {
        track_id: id,
        position: Vec2::new(x, y),
        yaw: 0.0,
        speed: 0.0,
        length,
        width,
        class,
        p_car: if class == AgentClass::Car { 1.0 } else { 0.0 },
    }
}

/// Five logged frames, three steps. The logged ego climbs steeply (0.5, 2) m per step with yaw
/// 0, so the simulated ego (1 m per step along +x) leaves its logged path at once. A car at
/// (15, 0) is controlled (pushed 1 m per step, its log stands still), a car at (-10, 8) and a
/// pedestrian at (10, -10) replay their (static) logs.
pub(super) fn synthetic() -> (Scenario, Rollout) {
    let frames = (0..5)
        .map(|k| LoggedFrame {
            frame_index: k,
            timestamp_ns: k as i64 * 100_000_000,
            ego: Pose2::new(0.5 * k as f64, 2.0 * k as f64, 0.0),
            ego_speed: 0.0,
            agents: vec![
                agent(CONTROLLED_ID, 15.0, 0.0, AgentClass::Car, 4.5, 1.8),
                agent(REPLAYED_ID, -10.0, 8.0, AgentClass::Car, 4.5, 1.8),
                agent(PEDESTRIAN_ID, 10.0, -10.0, AgentClass::Pedestrian, 0.6, 0.6),
            ],
        })
        .collect();
    let scenario = Scenario::from_frames(0, frames, 0, 3).expect("valid synthetic scenario");
    let rollout = {
        let mut inst = [Instance::new(&scenario, Push([CONTROLLED_ID]))];
        unroll(&mut inst, &ScriptedEgo::Advance(1.0))
            .expect("unroll")
            .remove(0)
    };
    (scenario, rollout)
}

/// The pixel under world point `p` when the view follows an ego at `ego`, with the default
/// 800 px / 80 m (10 px per metre) and +y up.
pub(super) fn px(ego: Vec2, p: Vec2) -> (u32, u32) {
    let x = 400.0 + (p.x - ego.x) * 10.0;
    let y = 400.0 - (p.y - ego.y) * 10.0;
    (x.floor() as u32, y.floor() as u32)
}

pub(super) fn rgb(pix: &Pixmap, (x, y): (u32, u32)) -> [u8; 3] {
    let c = pix
        .pixel(x, y)
        .expect("pixel inside the image")
        .demultiply();
    [c.red(), c.green(), c.blue()]
}

pub(super) fn is_red([r, g, b]: [u8; 3]) -> bool {
    r > 180 && g < 90 && b < 90
}

pub(super) fn is_blue([r, g, b]: [u8; 3]) -> bool {
    b as i32 > r as i32 + 60 && b >= g
}

fn is_grey([r, g, b]: [u8; 3]) -> bool {
    let spread = r.max(g).max(b) - r.min(g).min(b);
    spread <= 6 && (90..=220).contains(&r)
}

fn any_near(pix: &Pixmap, (x, y): (u32, u32), f: impl Fn([u8; 3]) -> bool) -> bool {
    (x - 1..=x + 1).any(|i| (y - 1..=y + 1).any(|j| f(rgb(pix, (i, j)))))
}

fn all_near(pix: &Pixmap, (x, y): (u32, u32), f: impl Fn([u8; 3]) -> bool) -> bool {
    (x - 1..=x + 1).all(|i| (y - 1..=y + 1).all(|j| f(rgb(pix, (i, j)))))
}

fn frame(t: usize, opts: &RenderOptions) -> Pixmap {
    let (s, r) = synthetic();
    render_frame(&s, &r, t, opts).expect("render")
}

#[test]
fn the_synthetic_rollout_is_what_the_tests_assume() {
    let (_, r) = synthetic();
    assert_eq!(r.ego[3].position(), Vec2::new(3.0, 0.0));
    assert_eq!(r.controlled_at(3)[0].position, Vec2::new(18.0, 0.0));
}

#[test]
fn ego_centre_is_red_and_the_view_follows_it() {
    let opts = RenderOptions::default();
    for t in [0, 2, 3] {
        let pix = frame(t, &opts);
        assert!(
            is_red(rgb(&pix, (400, 400))),
            "step {t}: {:?}",
            rgb(&pix, (400, 400))
        );
    }
}

#[test]
fn controlled_agent_is_blue_at_its_simulated_state() {
    let pix = frame(3, &RenderOptions::default());
    let ego = Vec2::new(3.0, 0.0);
    let sim = px(ego, Vec2::new(18.0, 0.0));
    assert!(is_blue(rgb(&pix, sim)), "{:?}", rgb(&pix, sim));
    // Its logged position (15, 0) is 0.75 m behind the simulated box: nothing is drawn there.
    let logged = px(ego, Vec2::new(15.0, 0.0));
    assert_eq!(rgb(&pix, logged), RenderOptions::default().background.0);
}

#[test]
fn replayed_vehicle_is_grey_above_the_ego_because_y_points_up() {
    let opts = RenderOptions::default();
    let pix = frame(3, &opts);
    let ego = Vec2::new(3.0, 0.0);
    let at = px(ego, Vec2::new(-10.0, 8.0));
    assert!(at.1 < 400, "+y must be drawn above the centre");
    assert!(is_grey(rgb(&pix, at)), "{:?}", rgb(&pix, at));
    // The mirror image (y flipped the wrong way) is empty.
    let mirrored = px(ego, Vec2::new(-10.0, -8.0));
    assert_eq!(rgb(&pix, mirrored), opts.background.0);
}

#[test]
fn pedestrian_is_a_lighter_grey_than_a_replayed_vehicle() {
    let pix = frame(3, &RenderOptions::default());
    let ego = Vec2::new(3.0, 0.0);
    let ped = rgb(&pix, px(ego, Vec2::new(10.0, -10.0)));
    let car = rgb(&pix, px(ego, Vec2::new(-10.0, 8.0)));
    assert!(is_grey(ped) && is_grey(car), "{ped:?} {car:?}");
    assert!(ped[0] > car[0] + 30, "pedestrian {ped:?} vs car {car:?}");
}

#[test]
fn far_background_is_the_background_colour() {
    let opts = RenderOptions {
        background: Rgb::new(10, 200, 30),
        ..RenderOptions::default()
    };
    let pix = frame(1, &opts);
    for p in [(795, 5), (5, 5), (795, 795), (600, 700)] {
        assert_eq!(rgb(&pix, p), [10, 200, 30], "at {p:?}");
    }
}

#[test]
fn behaviour_labels_pick_distinct_shades_of_blue() {
    let shade = |label: Option<BehaviourLabel>| {
        let mut opts = RenderOptions::default();
        if let Some(l) = label {
            opts.track_styles.insert(CONTROLLED_ID, l);
        }
        let pix = frame(3, &opts);
        rgb(&pix, px(Vec2::new(3.0, 0.0), Vec2::new(18.0, 0.0)))
    };
    let aggressive = shade(Some(BehaviourLabel::Aggressive));
    let cautious = shade(Some(BehaviourLabel::Cautious));
    let plain = shade(None);
    for c in [aggressive, cautious, plain] {
        assert!(is_blue(c), "{c:?}");
    }
    let lum = |c: [u8; 3]| c.iter().map(|&v| v as u32).sum::<u32>();
    assert!(
        lum(aggressive) + 60 < lum(plain),
        "{aggressive:?} vs {plain:?}"
    );
    assert!(lum(plain) + 60 < lum(cautious), "{plain:?} vs {cautious:?}");
}

#[test]
fn logged_path_is_a_green_line_that_can_be_switched_off() {
    let ego = Vec2::new(3.0, 0.0);
    // Midway between logged steps 2 (1, 4) and 3 (1.5, 6).
    let on_path = px(ego, Vec2::new(1.25, 5.0));
    let green = |[r, g, b]: [u8; 3]| g as i32 > r as i32 + 50 && g as i32 > b as i32 + 30;
    let pix = frame(3, &RenderOptions::default());
    assert!(any_near(&pix, on_path, green));
    let opts = RenderOptions {
        draw_logged_path: false,
        ..RenderOptions::default()
    };
    let bg = opts.background.0;
    assert!(all_near(&frame(3, &opts), on_path, |c| c == bg));
}

#[test]
fn simulated_path_is_a_dark_red_line_behind_the_ego() {
    let ego = Vec2::new(3.0, 0.0);
    // Behind the ego's rear (x = 0.565) on the straight simulated path from (0, 0).
    let behind = px(ego, Vec2::new(0.3, -0.05));
    let dark_red = |[r, g, b]: [u8; 3]| r > 120 && (g as i32) < r as i32 - 80 && b < 80;
    let pix = frame(3, &RenderOptions::default());
    assert!(dark_red(rgb(&pix, behind)), "{:?}", rgb(&pix, behind));
    let opts = RenderOptions {
        draw_simulated_path: false,
        ..RenderOptions::default()
    };
    assert_eq!(rgb(&frame(3, &opts), behind), opts.background.0);
}

#[test]
fn planned_trajectory_is_drawn_when_given_and_enabled() {
    let (s, r) = synthetic();
    let plans: Vec<Vec<Pose2>> = (0..=3)
        .map(|t| {
            (0..=10)
                .map(|k| Pose2::new(t as f64 + k as f64, -5.0, 0.0))
                .collect()
        })
        .collect();
    let at = px(Vec2::new(0.0, 0.0), Vec2::new(5.0, -5.0));
    let orange = |[r, g, b]: [u8; 3]| r > 200 && (100..=180).contains(&g) && b < 60;
    let opts = RenderOptions::default();
    let pix = Renderer::new(&s, &r, &opts)
        .expect("renderer")
        .with_planned(&plans)
        .frame(0)
        .expect("frame");
    assert!(any_near(&pix, at, orange), "{:?}", rgb(&pix, at));
    let off = RenderOptions {
        draw_planned: false,
        ..RenderOptions::default()
    };
    let pix = Renderer::new(&s, &r, &off)
        .expect("renderer")
        .with_planned(&plans)
        .frame(0)
        .expect("frame");
    assert_eq!(rgb(&pix, at), off.background.0);
}

#[test]
fn heat_map_is_drawn_under_the_agents_on_a_log_scale() {
    let (s, r) = synthetic();
    let opts = RenderOptions::default();
    // Strong in the upper half of the frame at step 0 (world y > 20), weak just left of the
    // centre, absent elsewhere.
    let field = |p: Vec2| {
        if p.y > 20.0 {
            1e4
        } else if p.x < -20.0 {
            3.0
        } else {
            0.0
        }
    };
    let pix = Renderer::new(&s, &r, &opts)
        .expect("renderer")
        .with_heat(field)
        .frame(0)
        .expect("frame");
    let strong = rgb(&pix, (700, 100));
    let weak = rgb(&pix, (100, 600));
    assert!(strong[0] as i32 > strong[2] as i32 + 60, "warm: {strong:?}");
    assert_ne!(weak, opts.background.0);
    // Log scale: 3 is far nearer the bottom of the 1..1e5 ramp than 1e4, so it is paler.
    let dist = |c: [u8; 3]| {
        c.iter()
            .zip(opts.background.0)
            .map(|(&a, b)| (a as i32 - b as i32).abs())
            .sum::<i32>()
    };
    assert!(dist(weak) * 2 < dist(strong), "{weak:?} vs {strong:?}");
    assert_eq!(rgb(&pix, (700, 700)), opts.background.0);
    // Agents stay on top: the ego at the centre and the controlled car at (15, 0).
    assert!(is_red(rgb(&pix, (400, 400))));
    assert!(is_blue(rgb(&pix, px(Vec2::zeros(), Vec2::new(15.0, 0.0)))));
}

#[test]
fn heat_map_per_step_sees_the_step() {
    let (s, r) = synthetic();
    let opts = RenderOptions::default();
    let renderer = Renderer::new(&s, &r, &opts)
        .expect("renderer")
        .with_heat_per_step(|t, _| if t == 2 { 1e3 } else { 0.0 });
    let bg = opts.background.0;
    assert_eq!(rgb(&renderer.frame(1).expect("frame"), (700, 700)), bg);
    assert_ne!(rgb(&renderer.frame(2).expect("frame"), (700, 700)), bg);
}

#[test]
fn fixed_view_stays_put_while_the_ego_moves() {
    let opts = RenderOptions {
        view: ViewMode::Fixed,
        ..RenderOptions::default()
    };
    // The paths span (0, 0)..(3, 6): the view is centred on (1.5, 3) and, being small, keeps
    // the minimum 80 m width.
    let centre = Vec2::new(1.5, 3.0);
    for t in [0usize, 3] {
        let pix = frame(t, &opts);
        let ego = Vec2::new(t as f64, 0.0);
        assert!(is_red(rgb(&pix, px(centre, ego))), "step {t}");
    }
    // Step 0's ego position is empty at step 3 (the ego moved 3 m on).
    let pix = frame(3, &opts);
    let bg = opts.background.0;
    let left_of_ego = px(centre, Vec2::new(-1.5, 0.9));
    assert_eq!(rgb(&pix, left_of_ego), bg);
}

#[test]
fn fixed_view_widens_to_fit_a_long_unroll() {
    let (s, r) = synthetic();
    let far = Rollout {
        ego: vec![
            Pose2::new(0.0, 0.0, 0.0),
            Pose2::new(100.0, 0.0, 0.0),
            Pose2::new(200.0, 0.0, 0.0),
            Pose2::new(300.0, 0.0, 0.0),
        ],
        ..r
    };
    let opts = RenderOptions {
        view: ViewMode::Fixed,
        ..RenderOptions::default()
    };
    let v = view::fixed_view(&opts, &s, &far).expect("fixed view");
    assert!(v.metres_per_width() >= 300.0 + 2.0 * 45.0 - 1e-9);
    for p in &far.ego {
        let (x, _) = v.to_px(p.position());
        assert!((0.0..800.0).contains(&x));
    }
}

#[test]
fn png_decodes_with_the_right_size_and_pixels() {
    let (s, r) = synthetic();
    let opts = RenderOptions {
        width: 320,
        height: 240,
        ..RenderOptions::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("frame.png");
    save_png(&s, &r, 2, &opts, &path).expect("save png");
    let png = Pixmap::load_png(&path).expect("decode png");
    assert_eq!((png.width(), png.height()), (320, 240));
    let direct = render_frame(&s, &r, 2, &opts).expect("render");
    assert_eq!(png.data(), direct.data());
    assert!(is_red(rgb(&png, (160, 120))));
}

pub(super) fn decode_gif(bytes: &[u8]) -> (u16, u16, Vec<(u16, Vec<u8>)>) {
    let mut o = gif::DecodeOptions::new();
    o.set_color_output(gif::ColorOutput::RGBA);
    let mut d = o.read_info(bytes).expect("gif header");
    let (w, h) = (d.width(), d.height());
    let mut frames = Vec::new();
    while let Some(f) = d.read_next_frame().expect("gif frame") {
        frames.push((f.delay, f.buffer.to_vec()));
    }
    (w, h, frames)
}

#[test]
fn gif_has_one_frame_per_step_with_the_delay_and_colours() {
    let (s, r) = synthetic();
    let opts = RenderOptions::default();
    let bytes = render_gif_bytes(&s, &r, &opts).expect("gif");
    let (w, h, frames) = decode_gif(&bytes);
    assert_eq!((w, h), (800, 800));
    assert_eq!(frames.len(), s.steps + 1);
    let at = |buf: &[u8], (x, y): (u32, u32)| {
        let i = 4 * (y as usize * 800 + x as usize);
        [buf[i], buf[i + 1], buf[i + 2]]
    };
    for (t, (delay, buf)) in frames.iter().enumerate() {
        assert_eq!(*delay, 10, "frame {t}");
        // Exact colours survive the fixed palette.
        assert_eq!(at(buf, (795, 5)), opts.background.0);
        assert_eq!(at(buf, (400, 400)), style::EGO.fill.0, "frame {t}");
    }
    let sim = px(Vec2::new(3.0, 0.0), Vec2::new(18.0, 0.0));
    assert!(is_blue(at(&frames[3].1, sim)));
}

#[test]
fn gif_is_deterministic_and_save_gif_writes_the_same_bytes() {
    let (s, r) = synthetic();
    let opts = RenderOptions {
        width: 200,
        height: 160,
        frame_delay_ms: 50,
        ..RenderOptions::default()
    };
    let a = render_gif_bytes(&s, &r, &opts).expect("gif");
    let b = render_gif_bytes(&s, &r, &opts).expect("gif");
    assert_eq!(a, b);
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("unroll.gif");
    save_gif(&s, &r, &opts, &path).expect("save gif");
    assert_eq!(std::fs::read(&path).expect("read back"), a);
    let (w, h, frames) = decode_gif(&a);
    assert_eq!((w, h, frames.len(), frames[0].0), (200, 160, 4, 5));
}

#[test]
fn palette_keeps_fixed_colours_exact_and_maps_others_nearby() {
    let bg = Rgb::new(0xf4, 0xf4, 0xf1);
    let p = Palette::new(bg, &HeatOptions::default());
    assert!(p.rgb_table().len() <= 256 * 3);
    let one = |c: Rgb| {
        let mut pm = Pixmap::new(1, 1).expect("pixmap");
        pm.fill(c.to_skia());
        p.colour(p.index(&pm)[0]).expect("index in palette")
    };
    for c in std::iter::once(bg).chain(style::FIXED_COLOURS) {
        assert_eq!(one(c), c);
    }
    for c in [
        Rgb::new(200, 100, 50),
        Rgb::new(17, 230, 140),
        Rgb::new(128, 128, 129),
    ] {
        let q = one(c);
        let err = (0..3)
            .map(|i| (q.0[i] as i32 - c.0[i] as i32).abs())
            .max()
            .unwrap_or(0);
        assert!(err <= 40, "{c} -> {q}");
    }
}

fn bad_field(opts: &RenderOptions) -> &'static str {
    let (s, r) = synthetic();
    match render_frame(&s, &r, 0, opts) {
        Err(RenderError::BadOption { field, .. }) => field,
        other => panic!("expected a bad option, got {other:?}"),
    }
}

#[test]
fn bad_options_name_their_field() {
    let d = RenderOptions::default;
    assert_eq!(bad_field(&RenderOptions { width: 0, ..d() }), "width");
    assert_eq!(bad_field(&RenderOptions { height: 0, ..d() }), "height");
    assert_eq!(
        bad_field(&RenderOptions {
            width: 100_000,
            ..d()
        }),
        "width"
    );
    for m in [f64::NAN, f64::INFINITY, 0.0, -5.0] {
        let o = RenderOptions {
            metres_per_width: m,
            ..d()
        };
        assert_eq!(bad_field(&o), "metres_per_width");
    }
    for ms in [0, 15, 1_000_000] {
        let o = RenderOptions {
            frame_delay_ms: ms,
            ..d()
        };
        assert_eq!(bad_field(&o), "frame_delay_ms");
    }
    let heat = |h: HeatOptions| RenderOptions { heat: h, ..d() };
    let hd = HeatOptions::default;
    assert_eq!(
        bad_field(&heat(HeatOptions { cell_px: 0, ..hd() })),
        "heat.cell_px"
    );
    assert_eq!(
        bad_field(&heat(HeatOptions { min: 0.0, ..hd() })),
        "heat.min"
    );
    assert_eq!(
        bad_field(&heat(HeatOptions { max: 0.5, ..hd() })),
        "heat.max"
    );
    assert_eq!(
        bad_field(&heat(HeatOptions {
            opacity: 1.5,
            ..hd()
        })),
        "heat.opacity"
    );
    let msg = RenderError::BadOption {
        field: "width",
        reason: "x".into(),
    }
    .to_string();
    assert!(msg.contains("`width`"), "{msg}");
}

#[test]
fn steps_beyond_the_rollout_and_mismatched_rollouts_are_rejected() {
    let (s, r) = synthetic();
    let opts = RenderOptions::default();
    assert!(matches!(
        render_frame(&s, &r, 4, &opts),
        Err(RenderError::StepOutOfRange { t: 4, steps: 3 })
    ));
    let short = Rollout {
        ego: r.ego[..3].to_vec(),
        ..r.clone()
    };
    assert!(matches!(
        render_frame(&s, &short, 0, &opts),
        Err(RenderError::Mismatch { field: "ego", .. })
    ));
    let other = Rollout { steps: 2, ..r };
    assert!(matches!(
        render_gif_bytes(&s, &other, &opts),
        Err(RenderError::Mismatch { field: "steps", .. })
    ));
}

#[test]
fn io_errors_name_the_output_path() {
    let (s, r) = synthetic();
    let path = std::path::Path::new("/nonexistent-drfsearch-dir/frame.png");
    let err = save_png(&s, &r, 0, &RenderOptions::default(), path).expect_err("must fail");
    assert!(matches!(&err, RenderError::Io { path: p, .. } if p == path));
    assert!(
        err.to_string()
            .contains("/nonexistent-drfsearch-dir/frame.png")
    );
    let err = save_gif(&s, &r, &RenderOptions::default(), path).expect_err("must fail");
    assert!(matches!(err, RenderError::Io { .. }));
}

#[test]
fn options_round_trip_through_toml_and_json_with_defaults() {
    let mut opts = RenderOptions {
        width: 640,
        background: Rgb::new(1, 2, 255),
        view: ViewMode::Fixed,
        ..RenderOptions::default()
    };
    opts.track_styles = BTreeMap::from([
        (TrackId(7), BehaviourLabel::Aggressive),
        (TrackId(9), BehaviourLabel::Cautious),
    ]);
    let json = serde_json::to_string(&opts).expect("json");
    assert!(json.contains("\"#0102ff\""), "{json}");
    let back: RenderOptions = serde_json::from_str(&json).expect("json back");
    assert_eq!(back, opts);
    let text = toml::to_string(&opts).expect("toml");
    let back: RenderOptions = toml::from_str(&text).expect("toml back");
    assert_eq!(back, opts, "{text}");
    let partial: RenderOptions =
        toml::from_str("width = 400\nview = \"fixed\"\n[heat]\nmax = 2e4\n").expect("toml");
    assert_eq!(partial.width, 400);
    assert_eq!(partial.view, ViewMode::Fixed);
    assert_eq!(partial.heat.max, 2e4);
    assert_eq!(partial.height, 800);
    assert_eq!(partial.heat.cell_px, 4);
    assert!(toml::from_str::<RenderOptions>("widht = 3").is_err());
    assert!(toml::from_str::<RenderOptions>("background = \"red\"").is_err());
    assert_eq!("#A0b1c2".parse::<Rgb>(), Ok(Rgb::new(0xa0, 0xb1, 0xc2)));
    assert!("#12345".parse::<Rgb>().is_err());
    assert_eq!("cautious".parse(), Ok(BehaviourLabel::Cautious));
    assert!("bold".parse::<BehaviourLabel>().is_err());
}

#[test]
fn scale_bar_lengths_are_round_numbers() {
    assert_eq!(scale_bar_metres(80.0), 10.0);
    assert_eq!(scale_bar_metres(100.0), 20.0);
    assert_eq!(scale_bar_metres(300.0), 50.0);
    assert_eq!(scale_bar_metres(7.0), 1.0);
    assert!((scale_bar_metres(3.0) - 0.5).abs() < 1e-12);
}

#[test]
fn scale_bar_is_drawn_in_the_bottom_left_corner() {
    let opts = RenderOptions::default();
    // 10 m = 100 px from x = 20, at y = 780.
    let dark = |c: [u8; 3]| c.iter().all(|&v| v < 80);
    let pix = frame(0, &opts);
    assert!(dark(rgb(&pix, (70, 780))));
    assert!(!dark(rgb(&pix, (130, 780))));
    let off = RenderOptions {
        draw_scale_bar: false,
        ..RenderOptions::default()
    };
    assert_eq!(rgb(&frame(0, &off), (70, 780)), off.background.0);
}

/// The real sample: scene 0, the default 40-step window from frame 0, log replay. Writes
/// `/tmp/drfsearch_render_sample.png` (and `.gif`) for a look.
#[test]
fn renders_a_frame_of_the_real_lyft_sample() {
    let path = crate::testdata::require_lyft_sample();
    let scene = crate::zarr::ZarrDataset::open(&path)
        .expect("open sample")
        .load_scene(0)
        .expect("load scene 0");
    let scenario =
        Scenario::from_scene(&scene, &crate::scenario::ScenarioConfig::default()).expect("window");
    let rollout = unroll(
        &mut [Instance::new(&scenario, LogReplay)],
        &ScriptedEgo::Replay,
    )
    .expect("unroll")
    .remove(0);
    let opts = RenderOptions::default();
    let renderer = Renderer::new(&scenario, &rollout, &opts).expect("renderer");
    let pix = renderer.frame(0).expect("frame 0");
    assert!(is_red(rgb(&pix, (400, 400))));
    // README: agent 0 (a car, track 1) is at (-655.03, 1059.15), the ego at (-664.102,
    // 1069.474): 9.07 m right and 10.32 m below.
    let car = px(Vec2::new(-664.102, 1069.474), Vec2::new(-655.03, 1059.15));
    assert!(is_grey(rgb(&pix, car)), "{:?}", rgb(&pix, car));
    let grey = pix
        .pixels()
        .iter()
        .filter(|p| is_grey([p.red(), p.green(), p.blue()]))
        .count();
    assert!(
        grey > 2_000,
        "only {grey} grey pixels: are the agents drawn?"
    );
    pix.save_png("/tmp/drfsearch_render_sample.png")
        .expect("write /tmp/drfsearch_render_sample.png");
    // The last frame with a made-up field (a blob ahead of the ego) to eyeball the heat map.
    let ego = rollout.ego[40];
    let ahead = ego.position() + 15.0 * Vec2::new(ego.yaw.cos(), ego.yaw.sin());
    let heat = Renderer::new(&scenario, &rollout, &opts)
        .expect("renderer")
        .with_heat(move |p| 1e5 * (-(p - ahead).norm_squared() / 60.0).exp())
        .frame(40)
        .expect("frame 40");
    assert!(is_red(rgb(&heat, (400, 400))));
    heat.save_png("/tmp/drfsearch_render_sample_heat.png")
        .expect("write /tmp/drfsearch_render_sample_heat.png");
    let gif = renderer.gif_bytes().expect("gif");
    let (_, _, frames) = decode_gif(&gif);
    assert_eq!(frames.len(), 41);
    // The fixed palette stays close to the true colours, anti-aliased edges included.
    let err: u64 = frames[0]
        .1
        .iter()
        .zip(pix.data())
        .map(|(&a, &b)| (a as i64 - b as i64).unsigned_abs())
        .sum();
    let mean = err as f64 / pix.data().len() as f64;
    assert!(mean < 1.0, "mean GIF error {mean} per channel");
    let size = tiny_skia::IntSize::from_wh(800, 800).expect("size");
    Pixmap::from_vec(frames[20].1.clone(), size)
        .expect("gif frame as pixmap")
        .save_png("/tmp/drfsearch_render_sample_gif20.png")
        .expect("write /tmp/drfsearch_render_sample_gif20.png");
    std::fs::write("/tmp/drfsearch_render_sample.gif", gif).expect("write the sample gif");
}

/// Timings on the real sample (run in release: `cargo test --release -p drfsearch-sim --lib
/// render::tests::timing -- --ignored --nocapture`). The bounds are generous so that a loaded
/// machine does not fail it; the printed numbers are the report.
#[test]
#[ignore = "timing report; run in release"]
fn timing_on_the_real_sample() {
    use std::time::Instant;
    let path = crate::testdata::require_lyft_sample();
    let scene = crate::zarr::ZarrDataset::open(&path)
        .expect("open sample")
        .load_scene(0)
        .expect("load scene 0");
    let scenario =
        Scenario::from_scene(&scene, &crate::scenario::ScenarioConfig::default()).expect("window");
    let rollout = unroll(
        &mut [Instance::new(&scenario, LogReplay)],
        &ScriptedEgo::Replay,
    )
    .expect("unroll")
    .remove(0);
    let opts = RenderOptions::default();
    let renderer = Renderer::new(&scenario, &rollout, &opts).expect("renderer");
    let best = |f: &dyn Fn()| {
        let v: Vec<f64> = (0..15)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        // The minimum: the machine is shared, and interference only ever adds time.
        v.into_iter().fold(f64::INFINITY, f64::min)
    };
    let frame_ms = best(&|| {
        renderer.frame(20).expect("frame");
    });
    let heat = Renderer::new(&scenario, &rollout, &opts)
        .expect("renderer")
        .with_heat(|p| 1e4 * (-(p.x.sin() + p.y.cos()).powi(2)).exp());
    let heat_ms = best(&|| {
        heat.frame(20).expect("frame");
    });
    let flat = Renderer::new(&scenario, &rollout, &opts)
        .expect("renderer")
        .with_heat(|_| 10.0);
    let flat_ms = best(&|| {
        flat.frame(20).expect("frame");
    });
    println!("flat heat {flat_ms:.2} ms");
    let png_ms = best(&|| {
        renderer.png_bytes(20).expect("png");
    });
    let palette_ms = best(&|| {
        Palette::new(opts.background, &opts.heat);
    });
    let t0 = Instant::now();
    let gif = renderer.gif_bytes().expect("gif");
    let gif_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t0 = Instant::now();
    let gif_single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool")
        .install(|| renderer.gif_bytes().expect("gif"));
    let gif1_ms = t0.elapsed().as_secs_f64() * 1e3;
    assert_eq!(
        gif, gif_single,
        "the GIF must not depend on the thread count"
    );
    println!(
        "800x800 frame {frame_ms:.2} ms, with heat map {heat_ms:.2} ms, PNG bytes {png_ms:.2} ms, \
         palette {palette_ms:.2} ms; 41-frame GIF {gif_ms:.0} ms ({} threads), \
         {gif1_ms:.0} ms (1 thread), {} KiB",
        rayon::current_num_threads(),
        gif.len() / 1024
    );
    assert!(frame_ms < 100.0 && gif1_ms < 10_000.0);
}
