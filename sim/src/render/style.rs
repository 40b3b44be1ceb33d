//! The colour scheme: which fill and outline each kind of object gets.
//!
//! The set of colours is small and fixed (apart from the background and the heat ramp), which is
//! what lets GIF frames use one fixed palette instead of a per-frame quantiser.

use crate::render::options::{BehaviourLabel, Rgb};
use crate::scene::{AgentClass, AgentState};

/// Fill and outline of a drawn object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Style {
    pub fill: Rgb,
    pub outline: Rgb,
}

pub(crate) const EGO: Style = Style {
    fill: Rgb::new(0xe0, 0x26, 0x2b),
    outline: Rgb::new(0x7a, 0x0a, 0x0e),
};
/// Controlled agent without a label.
pub(crate) const CONTROLLED: Style = Style {
    fill: Rgb::new(0x1f, 0x6f, 0xd6),
    outline: Rgb::new(0x0b, 0x36, 0x78),
};
pub(crate) const AGGRESSIVE: Style = Style {
    fill: Rgb::new(0x0b, 0x25, 0x80),
    outline: Rgb::new(0x03, 0x0e, 0x3a),
};
pub(crate) const CAUTIOUS: Style = Style {
    fill: Rgb::new(0x8c, 0xbe, 0xf5),
    outline: Rgb::new(0x3a, 0x6c, 0xb0),
};
/// Log-replayed vehicle.
pub(crate) const REPLAYED: Style = Style {
    fill: Rgb::new(0x8c, 0x8c, 0x8c),
    outline: Rgb::new(0x4a, 0x4a, 0x4a),
};
/// Log-replayed non-vehicle with a box (bicycles, motorcycles, unknown).
pub(crate) const NON_VEHICLE: Style = Style {
    fill: Rgb::new(0xbe, 0xbe, 0xbe),
    outline: Rgb::new(0x78, 0x78, 0x78),
};
/// Pedestrians, drawn as circles.
pub(crate) const PEDESTRIAN: Style = Style {
    fill: Rgb::new(0xcc, 0xcc, 0xcc),
    outline: Rgb::new(0x80, 0x80, 0x80),
};

pub(crate) const LOGGED_PATH: Rgb = Rgb::new(0x2e, 0x9e, 0x4f);
pub(crate) const SIMULATED_PATH: Rgb = Rgb::new(0xa0, 0x14, 0x14);
pub(crate) const PLANNED_PATH: Rgb = Rgb::new(0xff, 0x8c, 0x00);
pub(crate) const SCALE_BAR: Rgb = Rgb::new(0x20, 0x20, 0x20);

/// Collision marker (a star at the place of contact), and the text that reports the collision.
pub(crate) const COLLISION: Style = Style {
    fill: Rgb::new(0xe8, 0x11, 0x9b),
    outline: Rgb::new(0x5c, 0x00, 0x40),
};
/// Boxes behind overlay text (clock, legend) and their border.
pub(crate) const LABEL_BOX: Style = Style {
    fill: Rgb::new(0xff, 0xff, 0xff),
    outline: Rgb::new(0x9a, 0x9a, 0x9a),
};
/// Overlay text.
pub(crate) const TEXT: Rgb = SCALE_BAR;
/// The line between the panels of a comparison.
pub(crate) const SEPARATOR: Rgb = SCALE_BAR;

/// The colours only overlays use. They enter the GIF palette only when an overlay is drawn, so
/// that renders without overlays keep their palette (and bytes).
pub(crate) const OVERLAY_COLOURS: [Rgb; 4] = [
    COLLISION.fill,
    COLLISION.outline,
    LABEL_BOX.fill,
    LABEL_BOX.outline,
];

/// The heat ramp from the lowest drawn value (0) to saturation (1).
pub(crate) const HEAT_RAMP: [(f32, Rgb); 3] = [
    (0.0, Rgb::new(0xff, 0xe0, 0x66)),
    (0.5, Rgb::new(0xff, 0x80, 0x1a)),
    (1.0, Rgb::new(0xb0, 0x00, 0x26)),
];

/// Every fixed colour a frame may contain exactly (the background and heat ramp apart).
pub(crate) const FIXED_COLOURS: [Rgb; 18] = [
    EGO.fill,
    EGO.outline,
    CONTROLLED.fill,
    CONTROLLED.outline,
    AGGRESSIVE.fill,
    AGGRESSIVE.outline,
    CAUTIOUS.fill,
    CAUTIOUS.outline,
    REPLAYED.fill,
    REPLAYED.outline,
    NON_VEHICLE.fill,
    NON_VEHICLE.outline,
    PEDESTRIAN.fill,
    PEDESTRIAN.outline,
    LOGGED_PATH,
    SIMULATED_PATH,
    PLANNED_PATH,
    SCALE_BAR,
];

/// The style of a controlled agent with this label.
pub(crate) fn controlled_style(label: Option<BehaviourLabel>) -> Style {
    match label {
        None => CONTROLLED,
        Some(BehaviourLabel::Aggressive) => AGGRESSIVE,
        Some(BehaviourLabel::Cautious) => CAUTIOUS,
    }
}

/// How a log-replayed agent is drawn.
pub(crate) fn replayed_style(agent: &AgentState) -> Style {
    if agent.class.is_vehicle() {
        REPLAYED
    } else if agent.class == AgentClass::Pedestrian {
        PEDESTRIAN
    } else {
        NON_VEHICLE
    }
}

/// The heat ramp's colour at `u` in `[0, 1]`.
pub(crate) fn heat_colour(u: f32) -> [f32; 3] {
    let u = u.clamp(0.0, 1.0);
    let mut k = 0;
    while k + 2 < HEAT_RAMP.len() && u > HEAT_RAMP[k + 1].0 {
        k += 1;
    }
    let (u0, c0) = HEAT_RAMP[k];
    let (u1, c1) = HEAT_RAMP[k + 1];
    let s = ((u - u0) / (u1 - u0)).clamp(0.0, 1.0);
    let mut out = [0.0; 3];
    for (i, o) in out.iter_mut().enumerate() {
        *o = c0.0[i] as f32 + s * (c1.0[i] as f32 - c0.0[i] as f32);
    }
    out
}

/// The heat ramp's opacity at `u` in `[0, 1]` for a layer of maximum opacity `opacity`: it
/// fades in from nothing at `u = 0`, so the field's support has no hard edge.
pub(crate) fn heat_alpha(opacity: f32, u: f32) -> f32 {
    opacity * u.clamp(0.0, 1.0).sqrt()
}
