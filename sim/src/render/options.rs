//! What a rendering looks like: image size, view, colours, layers and per-track styles.
//!
//! Options are plain serde data (so the CLI can read them from TOML or JSON with every field
//! optional) and are checked once by [`RenderOptions::validate`], which names the bad field.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::ids::TrackId;
use crate::render::RenderError;

/// The largest image side accepted (GIF frames are limited to `u16`, and this keeps a frame's
/// buffer far below a gigabyte).
pub const MAX_SIDE_PX: u32 = 8192;

/// An opaque sRGB colour, written `"#rrggbb"` in config files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Rgb(pub [u8; 3]);

impl Rgb {
    pub const fn new(r: u8, g: u8, b: u8) -> Self {
        Self([r, g, b])
    }

    pub(crate) fn to_skia(self) -> tiny_skia::Color {
        tiny_skia::Color::from_rgba8(self.0[0], self.0[1], self.0[2], 255)
    }
}

impl fmt::Display for Rgb {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let [r, g, b] = self.0;
        write!(f, "#{r:02x}{g:02x}{b:02x}")
    }
}

/// Why a colour did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("colour `{0}` is not of the form #rrggbb")]
pub struct ParseRgbError(pub String);

impl FromStr for Rgb {
    type Err = ParseRgbError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || ParseRgbError(s.to_string());
        let hex = s.strip_prefix('#').ok_or_else(bad)?;
        if hex.len() != 6 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(bad());
        }
        let byte = |i: usize| u8::from_str_radix(&hex[i..i + 2], 16).map_err(|_| bad());
        Ok(Rgb([byte(0)?, byte(2)?, byte(4)?]))
    }
}

impl TryFrom<String> for Rgb {
    type Error = ParseRgbError;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Rgb> for String {
    fn from(c: Rgb) -> String {
        c.to_string()
    }
}

/// Where the camera looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViewMode {
    /// Centred on the simulated ego at every frame, `metres_per_width` wide.
    #[default]
    FollowEgo,
    /// One view for the whole unroll: it covers the ego's logged and simulated paths with a
    /// margin, and is never narrower than `metres_per_width`.
    Fixed,
}

/// The behaviour a controlled (DRF) agent was given, which picks its shade of blue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BehaviourLabel {
    /// Dark blue.
    Aggressive,
    /// Light blue.
    Cautious,
}

impl BehaviourLabel {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Aggressive => "aggressive",
            Self::Cautious => "cautious",
        }
    }
}

/// Why a behaviour label did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown behaviour label `{0}` (expected aggressive or cautious)")]
pub struct ParseLabelError(pub String);

impl FromStr for BehaviourLabel {
    type Err = ParseLabelError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "aggressive" => Ok(Self::Aggressive),
            "cautious" => Ok(Self::Cautious),
            _ => Err(ParseLabelError(s.to_string())),
        }
    }
}

/// How a scalar field (for example a DRF risk field) is drawn under the agents.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeatOptions {
    /// The field is evaluated once per cell of this many pixels (then smoothed bilinearly).
    pub cell_px: u32,
    /// Values at or below this are not drawn; the colour ramp is logarithmic from here...
    pub min: f64,
    /// ...to here, where it saturates. Fixed bounds keep the colours of a GIF's frames
    /// comparable.
    pub max: f64,
    /// Opacity of the ramp at `max`, in `[0, 1]`.
    pub opacity: f32,
}

impl Default for HeatOptions {
    fn default() -> Self {
        Self {
            cell_px: 4,
            min: 1.0,
            max: 1e5,
            opacity: 0.6,
        }
    }
}

/// Annotations drawn over the scene, all off by default (so plain renders stay as they were).
///
/// They make a frame readable on its own, as in the seed paper's Fig. 4: which moment it is,
/// how fast the ego goes, where it collided, and what the colours mean. Text sizes follow the
/// image like line widths do (the sizes below are at 800 px).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OverlayOptions {
    /// A box in the top-left corner: the title (where one is given), the time `t = 1.3 s`,
    /// `step k/N`, the ego's speed in m/s and, from the first collision on, what it hit.
    pub clock: bool,
    /// A marker at the place of each collision (the first with each agent), from its frame on.
    pub collisions: bool,
    /// A legend of the colours in the bottom-right corner.
    pub legend: bool,
    /// Body text height in pixels at 800 px (titles are a little larger).
    pub text_px: f32,
}

impl Default for OverlayOptions {
    fn default() -> Self {
        Self {
            clock: false,
            collisions: false,
            legend: false,
            text_px: 15.0,
        }
    }
}

impl OverlayOptions {
    /// Every overlay on (what a comparison uses).
    pub fn all() -> Self {
        Self {
            clock: true,
            collisions: true,
            legend: true,
            ..Self::default()
        }
    }

    /// Whether anything at all is drawn.
    pub fn any(&self) -> bool {
        self.clock || self.collisions || self.legend
    }
}

/// Everything that decides how a frame looks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderOptions {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Metres of world shown across the image width (the height follows the aspect ratio).
    pub metres_per_width: f64,
    pub view: ViewMode,
    pub background: Rgb,
    /// Draw the ego's logged path over the whole window as a thin green line.
    pub draw_logged_path: bool,
    /// Draw the ego's simulated path up to the current step as a thin dark-red line.
    pub draw_simulated_path: bool,
    /// Draw the planned trajectory, where one is given (see `Renderer::with_planned`).
    pub draw_planned: bool,
    /// Draw a scale bar in the bottom-left corner (see `scale_bar_metres`).
    pub draw_scale_bar: bool,
    /// GIF frame delay in milliseconds, a multiple of 10 (100 = real time at 10 Hz).
    pub frame_delay_ms: u32,
    /// Shades for controlled agents by track; unlisted controlled agents are plain blue.
    pub track_styles: BTreeMap<TrackId, BehaviourLabel>,
    pub heat: HeatOptions,
    /// Time, speed, collision markers and legend (none by default).
    pub overlays: OverlayOptions,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            width: 800,
            height: 800,
            metres_per_width: 80.0,
            view: ViewMode::FollowEgo,
            background: Rgb::new(0xf4, 0xf4, 0xf1),
            draw_logged_path: true,
            draw_simulated_path: true,
            draw_planned: true,
            draw_scale_bar: true,
            frame_delay_ms: 100,
            track_styles: BTreeMap::new(),
            heat: HeatOptions::default(),
            overlays: OverlayOptions::default(),
        }
    }
}

fn bad(field: &'static str, reason: impl Into<String>) -> RenderError {
    RenderError::BadOption {
        field,
        reason: reason.into(),
    }
}

impl RenderOptions {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), RenderError> {
        for (field, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_SIDE_PX {
                return Err(bad(field, format!("{v} px is outside 1..={MAX_SIDE_PX}")));
            }
        }
        if !(self.metres_per_width.is_finite() && self.metres_per_width > 0.0) {
            return Err(bad(
                "metres_per_width",
                format!("{} is not a positive finite length", self.metres_per_width),
            ));
        }
        if self.frame_delay_ms == 0
            || !self.frame_delay_ms.is_multiple_of(10)
            || self.frame_delay_ms > 10 * u16::MAX as u32
        {
            return Err(bad(
                "frame_delay_ms",
                format!(
                    "{} ms is not a multiple of 10 in 10..=655350",
                    self.frame_delay_ms
                ),
            ));
        }
        let h = &self.heat;
        if h.cell_px == 0 || h.cell_px > 64 {
            return Err(bad(
                "heat.cell_px",
                format!("{} is outside 1..=64", h.cell_px),
            ));
        }
        if !(h.min.is_finite() && h.min > 0.0) {
            return Err(bad(
                "heat.min",
                format!("{} is not positive and finite", h.min),
            ));
        }
        if !(h.max.is_finite() && h.max > h.min) {
            return Err(bad(
                "heat.max",
                format!("{} is not finite and above heat.min {}", h.max, h.min),
            ));
        }
        if !(0.0..=1.0).contains(&h.opacity) {
            return Err(bad(
                "heat.opacity",
                format!("{} is outside [0, 1]", h.opacity),
            ));
        }
        let t = self.overlays.text_px;
        if !(t.is_finite() && (4.0..=200.0).contains(&t)) {
            return Err(bad(
                "overlays.text_px",
                format!("{t} px is outside 4..=200"),
            ));
        }
        Ok(())
    }

    /// A scale factor for line widths: 1 at 800 px, proportional to the smaller image side.
    pub(crate) fn line_scale(&self) -> f32 {
        (self.width.min(self.height) as f32 / 800.0).max(0.5)
    }
}
