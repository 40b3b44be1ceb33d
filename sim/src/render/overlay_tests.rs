//! Tests of the overlays (clock, collision markers, legend, text) and of side-by-side
//! comparisons, on hand-built scenes and on the real Lyft sample.

use std::collections::BTreeMap;

use tiny_skia::Pixmap;

use super::compare::{self, Comparison, Panel};
use super::tests::{CONTROLLED_ID, Push, agent, decode_gif, rgb, synthetic};
use super::*;
use crate::TrackId;
use crate::geometry::{CollisionKind, Pose2, Vec2};
use crate::rollout::{Instance, LogReplay, ScriptedEgo, unroll};
use crate::scene::{AgentClass, LoggedFrame};

const PARKED_ID: TrackId = TrackId(2);

/// The ego starts at the origin and drives 1 m per step along +x into a parked car centred at
/// (6, 0): the boxes (ego 4.87 m, car 4.5 m long) first meet at step 2 (ego front 4.435 m, car
/// rear 3.75 m; at step 1 the front is at 3.435 m), head on. Three steps, log replay.
fn crash() -> (Scenario, Rollout) {
    let frames = (0..5)
        .map(|k| LoggedFrame {
            frame_index: k,
            timestamp_ns: k as i64 * 100_000_000,
            ego: Pose2::new(0.0, 0.0, 0.0),
            ego_speed: 0.0,
            agents: vec![agent(PARKED_ID, 6.0, 0.0, AgentClass::Car, 4.5, 1.8)],
        })
        .collect();
    let scenario = Scenario::from_frames(0, frames, 0, 3).expect("valid crash scenario");
    let rollout = unroll(
        &mut [Instance::new(&scenario, LogReplay)],
        &ScriptedEgo::Advance(1.0),
    )
    .expect("unroll")
    .remove(0);
    (scenario, rollout)
}

fn with_overlays(overlays: OverlayOptions) -> RenderOptions {
    RenderOptions {
        overlays,
        ..RenderOptions::default()
    }
}

fn count(pix: &Pixmap, region: (u32, u32, u32, u32), f: impl Fn([u8; 3]) -> bool) -> usize {
    let (x0, y0, x1, y1) = region;
    (y0..y1)
        .flat_map(|y| (x0..x1).map(move |x| (x, y)))
        .filter(|&p| f(rgb(pix, p)))
        .count()
}

fn region_differs(a: &Pixmap, b: &Pixmap, region: (u32, u32, u32, u32)) -> bool {
    let (x0, y0, x1, y1) = region;
    (y0..y1).any(|y| (x0..x1).any(|x| rgb(a, (x, y)) != rgb(b, (x, y))))
}

fn is_magenta(c: [u8; 3]) -> bool {
    c == style::COLLISION.fill.0
}

#[test]
fn overlays_are_off_by_default_and_change_nothing_then() {
    let opts = RenderOptions::default();
    assert!(!opts.overlays.any());
    let (s, r) = synthetic();
    let plain = render_frame(&s, &r, 2, &opts).expect("render");
    let titled = Renderer::new(&s, &r, &opts)
        .expect("renderer")
        .with_title("ignored without the clock")
        .frame(2)
        .expect("frame");
    assert_eq!(plain.data(), titled.data());
    // Without overlays the GIF palette has none of their colours.
    let p = Palette::new(opts.background, &opts.heat);
    let table = p.rgb_table();
    assert!(!table.chunks(3).any(|c| c == style::COLLISION.fill.0));
    let q = Palette::with_overlays(opts.background, &opts.heat);
    assert!(q.rgb_table().len() <= 256 * 3);
    for c in style::OVERLAY_COLOURS.into_iter().chain([opts.background]) {
        let mut pm = Pixmap::new(1, 1).expect("pixmap");
        pm.fill(c.to_skia());
        assert_eq!(q.colour(q.index(&pm)[0]), Some(c), "{c}");
    }
}

#[test]
fn clock_lines_say_time_step_speed_and_what_was_hit() {
    let (s, r) = crash();
    let marks = collision_marks(&s, &r).expect("marks");
    let lines = |t| {
        overlay::clock_lines(&s, &r, &marks, t)
            .into_iter()
            .map(|(l, _)| l)
            .collect::<Vec<_>>()
    };
    // Step 0 shows the logged speed (0), later steps 1 m per 0.1 s.
    assert_eq!(lines(0), ["t = 0.0 s   step 0/3", "ego speed 0.0 m/s"]);
    assert_eq!(lines(1), ["t = 0.1 s   step 1/3", "ego speed 10.0 m/s"]);
    assert_eq!(
        lines(3),
        [
            "t = 0.3 s   step 3/3",
            "ego speed 10.0 m/s",
            "collision: front with track 2 at 0.2 s"
        ]
    );
}

#[test]
fn clock_text_changes_pixels_in_its_box_and_nowhere_else() {
    let (s, r) = synthetic();
    let clock = with_overlays(OverlayOptions {
        clock: true,
        ..OverlayOptions::default()
    });
    let renderer = Renderer::new(&s, &r, &clock)
        .expect("renderer")
        .with_title("before: il-49ff (parent)");
    let f0 = renderer.frame(0).expect("frame 0");
    let f1 = renderer.frame(1).expect("frame 1");
    let plain1 = render_frame(&s, &r, 1, &RenderOptions::default()).expect("plain");
    // The box is in the top-left corner: white, with dark text in it.
    let corner = (0, 0, 400, 120);
    assert!(count(&f1, corner, |c| c == [255, 255, 255]) > 2_000);
    assert!(count(&f1, corner, |c| c.iter().all(|&v| v < 90)) > 100);
    // `t = 0.0 s   step 0/3` vs `t = 0.1 s   step 1/3`: the clock's pixels differ.
    assert!(region_differs(&f0, &f1, corner));
    // Below the box, the frame is the plain one.
    let rest = (0, 160, 800, 800);
    assert!(!region_differs(&f1, &plain1, rest));
    assert!(!region_differs(&f1, &plain1, (400, 0, 800, 160)));
}

#[test]
fn legend_shows_every_colour_in_the_bottom_right_corner() {
    let (s, r) = synthetic();
    let mut opts = with_overlays(OverlayOptions {
        legend: true,
        collisions: true,
        ..OverlayOptions::default()
    });
    opts.track_styles
        .insert(CONTROLLED_ID, BehaviourLabel::Aggressive);
    let pix = render_frame(&s, &r, 3, &opts).expect("render");
    let corner = (480, 560, 800, 800);
    for c in [
        style::EGO.fill,
        style::AGGRESSIVE.fill,
        style::CAUTIOUS.fill,
        style::REPLAYED.fill,
        style::COLLISION.fill,
        style::LOGGED_PATH,
        style::SIMULATED_PATH,
    ] {
        assert!(count(&pix, corner, |p| p == c.0) > 5, "{c} missing");
    }
    // Every controlled agent is labelled: no row for unlabelled ones (plain blue).
    assert_eq!(count(&pix, corner, |p| p == style::CONTROLLED.fill.0), 0);
    let entries = |opts: &RenderOptions| overlay::legend_entries(opts, &r, false).len();
    let unlabelled = with_overlays(OverlayOptions::all());
    assert_eq!(entries(&unlabelled), entries(&opts) + 1);
    let plain = render_frame(&s, &r, 3, &RenderOptions::default()).expect("render");
    let bg = RenderOptions::default().background.0;
    assert_eq!(count(&plain, corner, |p| p != bg), 0);
}

#[test]
fn collisions_are_found_as_the_metrics_find_them() {
    let (s, r) = crash();
    let marks = collision_marks(&s, &r).expect("marks");
    assert_eq!(
        marks,
        [CollisionMark {
            frame: 2,
            track_id: PARKED_ID,
            kind: CollisionKind::Front,
            at: Vec2::new(4.0, 0.0),
        }]
    );
    let m = crate::metrics::evaluate(&s, &r, &crate::metrics::MetricsConfig::default());
    let first = m.first_any_collision().expect("the metrics see the crash");
    assert_eq!(
        (first.frame, first.track_id, first.kind),
        (2, PARKED_ID, CollisionKind::Front)
    );
    let (s, r) = synthetic();
    assert!(collision_marks(&s, &r).expect("marks").is_empty());
    let cut = Rollout {
        ego: r.ego[..2].to_vec(),
        ..r
    };
    assert!(matches!(
        collision_marks(&s, &cut),
        Err(RenderError::Mismatch { field: "ego", .. })
    ));
}

#[test]
fn collision_marker_appears_from_the_first_collision_on() {
    let (s, r) = crash();
    let opts = with_overlays(OverlayOptions {
        collisions: true,
        ..OverlayOptions::default()
    });
    let renderer = Renderer::new(&s, &r, &opts).expect("renderer");
    assert_eq!(renderer.collision_marks().len(), 1);
    let all = (0, 0, 800, 800);
    for t in 0..=3 {
        let pix = renderer.frame(t).expect("frame");
        let magenta = count(&pix, all, is_magenta);
        if t < 2 {
            assert_eq!(magenta, 0, "step {t}: no marker before the collision");
        } else {
            assert!(magenta > 120, "step {t}: only {magenta} marker pixels");
            // At (4, 0), the view centred on the ego at (t, 0), 10 px per metre.
            let at = (400 + (4 - t as u32) * 10, 400);
            assert!(is_magenta(rgb(&pix, at)), "step {t}: {:?}", rgb(&pix, at));
        }
    }
    let off = render_frame(&s, &r, 3, &RenderOptions::default()).expect("render");
    assert_eq!(count(&off, all, is_magenta), 0);
}

/// The synthetic scene (3 steps) beside the same scene cut to 2 steps.
fn two_panels<'a>(
    long: (&'a Scenario, &'a Rollout),
    short: (&'a Scenario, &'a Rollout),
) -> [Panel<'a>; 2] {
    [
        Panel::new(long.0, long.1, "before: il-49ff… (parent)").with_track_styles(BTreeMap::from(
            [(CONTROLLED_ID, BehaviourLabel::Aggressive)],
        )),
        Panel::new(short.0, short.1, "after: il-86f8… (child)")
            .with_track_styles(BTreeMap::from([(CONTROLLED_ID, BehaviourLabel::Cautious)])),
    ]
}

fn short_synthetic() -> (Scenario, Rollout) {
    let (s, _) = synthetic();
    let s = s.with_steps(2);
    let r = unroll(
        &mut [Instance::new(&s, Push([CONTROLLED_ID]))],
        &ScriptedEgo::Advance(1.0),
    )
    .expect("unroll")
    .remove(0);
    (s, r)
}

fn small() -> RenderOptions {
    RenderOptions {
        width: 320,
        height: 240,
        ..compare::default_options()
    }
}

#[test]
fn comparison_gif_has_a_frame_per_step_of_the_longest_panel_and_the_summed_width() {
    let (s, r) = synthetic();
    let (ss, sr) = short_synthetic();
    assert_eq!((r.steps, sr.steps), (3, 2));
    let panels = two_panels((&s, &r), (&ss, &sr));
    let opts = small();
    let cmp = Comparison::new(&panels, &opts).expect("comparison");
    assert_eq!((cmp.frames(), cmp.size()), (4, (640, 240)));
    let (w, h, frames) = decode_gif(&cmp.gif_bytes().expect("gif"));
    assert_eq!((w, h, frames.len()), (640, 240, 4));
    assert!(frames.iter().all(|(delay, _)| *delay == 10));
    // The short panel holds its last frame; the long one goes on.
    let f2 = cmp.frame(2).expect("frame 2");
    let f3 = cmp.frame(3).expect("frame 3");
    assert!(!region_differs(&f2, &f3, (322, 0, 640, 240)));
    assert!(region_differs(&f2, &f3, (0, 0, 318, 240)));
    // A dark line separates the panels.
    for y in [5, 120, 235] {
        assert_eq!(rgb(&f3, (320, y)), style::SEPARATOR.0);
    }
    // Each panel is that panel's own render with the comparison's shared view, and its labels:
    // aggressive (dark) left, cautious (light) right.
    let dark = |c: [u8; 3]| c == style::AGGRESSIVE.fill.0;
    let light = |c: [u8; 3]| c == style::CAUTIOUS.fill.0;
    let scene = (0, 100, 640, 180);
    let left = count(&f3, (0, 100, 318, 180), dark);
    let right = count(&f3, (322, 100, 640, 180), light);
    assert!(left > 10 && right > 10, "{left} {right}");
    assert!(count(&f3, scene, |c| c == style::CONTROLLED.fill.0) == 0);
    assert!(matches!(
        cmp.frame(4),
        Err(RenderError::StepOutOfRange { t: 4, steps: 3 })
    ));
}

#[test]
fn mismatched_panels_name_the_panel_and_the_field() {
    let (s, r) = synthetic();
    let short = Rollout {
        ego: r.ego[..3].to_vec(),
        ..r.clone()
    };
    let panels = [
        Panel::new(&s, &r, "before"),
        Panel::new(&s, &short, "after: broken"),
    ];
    let err = Comparison::new(&panels, &small()).expect_err("mismatch");
    match &err {
        RenderError::Panel {
            index: 1,
            title,
            cause,
        } if title == "after: broken" => {
            assert!(matches!(
                **cause,
                RenderError::Mismatch { field: "ego", .. }
            ))
        }
        other => panic!("expected panel 1's mismatch, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("panel 1") && msg.contains("`ego`"), "{msg}");
    let bad_states = Rollout {
        controlled_states: r.controlled_states[1..].to_vec(),
        ..r.clone()
    };
    let panels = [Panel::new(&s, &bad_states, "x")];
    let msg = compare::gif_bytes(&panels, &small())
        .expect_err("mismatch")
        .to_string();
    assert!(msg.contains("`controlled_states`"), "{msg}");
    assert!(matches!(
        Comparison::new(&[], &small()),
        Err(RenderError::BadOption {
            field: "panels",
            ..
        })
    ));
    let wide = RenderOptions {
        width: 5000,
        ..small()
    };
    let panels = [Panel::new(&s, &r, "a"), Panel::new(&s, &r, "b")];
    assert!(matches!(
        Comparison::new(&panels, &wide),
        Err(RenderError::BadOption { field: "width", .. })
    ));
    let tiny_text = RenderOptions {
        overlays: OverlayOptions {
            text_px: 0.5,
            ..OverlayOptions::all()
        },
        ..small()
    };
    assert!(matches!(
        Comparison::new(&panels, &tiny_text),
        Err(RenderError::BadOption {
            field: "overlays.text_px",
            ..
        })
    ));
}

#[test]
fn comparison_bytes_are_deterministic_on_any_thread_count() {
    let (s, r) = crash();
    let (ss, sr) = synthetic();
    let panels = [
        Panel::new(&s, &r, "before: crashes"),
        Panel::new(&ss, &sr, "after"),
    ];
    let opts = RenderOptions {
        width: 200,
        height: 160,
        ..compare::default_options()
    };
    let a = compare::gif_bytes(&panels, &opts).expect("gif");
    let b = compare::gif_bytes(&panels, &opts).expect("gif");
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool")
        .install(|| compare::gif_bytes(&panels, &opts).expect("gif"));
    assert!(a == b && a == one, "GIF bytes differ between runs");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("before-after.gif");
    compare::save_gif(&panels, &opts, &path).expect("save");
    assert_eq!(std::fs::read(&path).expect("read back"), a);
    // Written through a temporary file that is gone afterwards.
    assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);
    let err = compare::save_gif(&panels, &opts, "/nonexistent-drfsearch-dir/x.gif")
        .expect_err("must fail");
    assert!(err.to_string().contains("/nonexistent-drfsearch-dir/x.gif"));
}

#[test]
fn text_is_cut_to_fit_and_unknown_characters_are_drawn() {
    let fonts = text::fonts().expect("bundled fonts");
    let st = text::TextStyle {
        weight: text::Weight::Bold,
        px: 16.0,
        colour: style::TEXT,
    };
    let long = "before: il-49ff0c1d2e3f4a5b6c7d8e9f (parent policy of the cycle)";
    let fit = fonts.fit(&st, long, 150.0);
    assert!(
        fit.ends_with('…') && fonts.width(&st, &fit) <= 150.0,
        "{fit}"
    );
    assert_eq!(fonts.fit(&st, "short", 150.0), "short");
    let mut a = Pixmap::new(60, 30).expect("pixmap");
    a.fill(tiny_skia::Color::WHITE);
    let mut b = a.clone();
    fonts.draw(&mut a, &st, "漢", 5.0, 20.0);
    fonts.draw(&mut b, &st, "?", 5.0, 20.0);
    assert_eq!(a.data(), b.data());
    assert!(a.pixels().iter().any(|p| p.red() < 100));
}

/// The real sample: scene 0, the default window, its DRF agents shaded by behaviour
/// (alternately aggressive and cautious). "Before" stops dead and is rear-ended by DRF track 1
/// at step 7; "after" replays the log. Writes `/tmp/drfsearch_compare_sample.gif` and frame 12
/// as `/tmp/drfsearch_compare_sample.png`.
#[test]
fn renders_a_comparison_of_the_real_lyft_sample() {
    use crate::search::{SearchConfig, select_agents, unroll_combination};
    let path = crate::testdata::require_lyft_sample();
    let scene = crate::zarr::ZarrDataset::open(&path)
        .expect("open sample")
        .load_scene(0)
        .expect("load scene 0");
    let scenario =
        Scenario::from_scene(&scene, &crate::scenario::ScenarioConfig::default()).expect("window");
    let cfg = SearchConfig::default();
    let agents = select_agents(&scenario, &cfg.selection).expect("agents");
    assert!(!agents.is_empty(), "the sample has DRF candidates");
    // Bit i set = agent i aggressive: alternate, so both shades show.
    let combination = (0..agents.len()).fold(0u64, |c, i| c | (((i % 2 == 0) as u64) << i));
    let styles: BTreeMap<TrackId, BehaviourLabel> = agents
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let l = if combination >> i & 1 == 1 {
                BehaviourLabel::Aggressive
            } else {
                BehaviourLabel::Cautious
            };
            (*id, l)
        })
        .collect();
    let run = |ego: &ScriptedEgo| {
        unroll_combination(&scenario, &agents, &cfg, ego, combination).expect("unroll")
    };
    let before = run(&ScriptedEgo::Stop);
    let after = run(&ScriptedEgo::Replay);
    let panels = [
        Panel::new(&scenario, &before, "before: stop (parent)").with_track_styles(styles.clone()),
        Panel::new(&scenario, &after, "after: replay (child)").with_track_styles(styles),
    ];
    let opts = compare::default_options();
    let cmp = Comparison::new(&panels, &opts).expect("comparison");
    let hit = cmp.panels()[0].collision_marks();
    assert_eq!(
        hit.iter()
            .map(|m| (m.frame, m.track_id))
            .collect::<Vec<_>>(),
        [(7, TrackId(1))],
        "{hit:?}"
    );
    assert!(cmp.panels()[1].collision_marks().is_empty());
    let gif = cmp.gif_bytes().expect("gif");
    let (w, h, frames) = decode_gif(&gif);
    assert_eq!((w, h, frames.len()), (1280, 640, scenario.steps + 1));
    let size = tiny_skia::IntSize::from_wh(1280, 640).expect("size");
    let frame =
        |k: usize| Pixmap::from_vec(frames[k].1.clone(), size).expect("gif frame as pixmap");
    // The marker (below the legend's star swatch, which sits at the bottom right) shows in
    // the left panel from step 7 on, never in the right one.
    let scene_left = (0, 0, 640, 480);
    let scene_right = (640, 0, 1280, 480);
    assert_eq!(count(&frame(6), scene_left, is_magenta), 0);
    for k in [7, 12, 40] {
        assert!(count(&frame(k), scene_left, is_magenta) > 50, "frame {k}");
        assert_eq!(count(&frame(k), scene_right, is_magenta), 0, "frame {k}");
    }
    frame(12)
        .save_png("/tmp/drfsearch_compare_sample.png")
        .expect("write /tmp/drfsearch_compare_sample.png");
    std::fs::write("/tmp/drfsearch_compare_sample.gif", &gif).expect("write the sample gif");
    // The same overlays on a single render (800 px, following the ego).
    let mut single = with_overlays(OverlayOptions::all());
    single.track_styles = panels[0].track_styles.clone();
    Renderer::new(&scenario, &before, &single)
        .expect("renderer")
        .with_title("before: stop (parent)")
        .save_png(12, "/tmp/drfsearch_render_sample_overlays.png")
        .expect("write /tmp/drfsearch_render_sample_overlays.png");
}
