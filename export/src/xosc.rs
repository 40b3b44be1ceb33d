//! OpenSCENARIO XML 1.2 (`.xosc`).
//!
//! The scenario is a replay in world coordinates, with no road network (the Lyft data carry
//! no usable map): every entity is declared with its box and class, placed by a
//! `TeleportAction` in `Init` when it is in the first frame, and driven by one timed
//! `FollowTrajectoryAction` whose polyline vertices are its states at each step it is present
//! (`Timing` absolute: a vertex's `time` is simulation time). An agent that enters the window
//! later is deleted in `Init` and added by an `AddEntityAction` at its first frame; one that
//! leaves early is deleted one step after its last. The pick's provenance (dataset and its
//! fingerprint, scene, start frame, combination, the behaviour of each DRF agent, the policy,
//! which ego trajectory) is in the `FileHeader` description and in `ParameterDeclarations`,
//! and each entity says its role in its `Properties`.
//!
//! Written with quick-xml's writer; [`read_trajectories`] reads the trajectories back for the
//! round-trip tests.

use std::collections::BTreeMap;

use drfsearch_sim::scene::AgentClass;
use quick_xml::Writer;
use quick_xml::events::{BytesDecl, Event};

use crate::{Entity, ExportError, Exported, State};

type W = Writer<Vec<u8>>;
type Io = std::io::Result<()>;

/// The scenario as an OpenSCENARIO 1.2 document.
pub fn to_string(e: &Exported) -> Result<String, ExportError> {
    let mut w = Writer::new_with_indent(Vec::new(), b' ', 2);
    write_document(&mut w, e).map_err(|err| ExportError::Xml(err.to_string()))?;
    let mut bytes = w.into_inner();
    bytes.push(b'\n');
    String::from_utf8(bytes).map_err(|err| ExportError::Xml(err.to_string()))
}

/// The name an entity has in the document.
pub fn entity_name(e: &Entity) -> String {
    match e.track {
        None => "ego".to_string(),
        Some(t) => format!("agent_{t}"),
    }
}

fn num(v: f64) -> String {
    // Rust prints the shortest decimal that reads back to the same f64, never an exponent:
    // an xsd:double, exact.
    format!("{v}")
}

/// `<tag attrs>inner</tag>`.
fn element(w: &mut W, tag: &str, attrs: &[(&str, &str)], inner: impl FnOnce(&mut W) -> Io) -> Io {
    w.create_element(tag)
        .with_attributes(attrs.iter().copied())
        .write_inner_content(inner)?;
    Ok(())
}

/// `<tag attrs/>`.
fn empty(w: &mut W, tag: &str, attrs: &[(&str, &str)]) -> Io {
    w.create_element(tag)
        .with_attributes(attrs.iter().copied())
        .write_empty()?;
    Ok(())
}

/// `<a><b>inner</b></a>` for a chain of tags without attributes.
fn nested(w: &mut W, tags: &[&str], inner: impl FnOnce(&mut W) -> Io) -> Io {
    match tags.split_first() {
        None => inner(w),
        Some((tag, rest)) => element(w, tag, &[], |w| nested(w, rest, inner)),
    }
}

fn write_document(w: &mut W, e: &Exported) -> Io {
    w.write_event(Event::Decl(BytesDecl::new("1.0", Some("UTF-8"), None)))?;
    let root = [
        ("xmlns:xsi", "http://www.w3.org/2001/XMLSchema-instance"),
        ("xsi:noNamespaceSchemaLocation", "OpenSCENARIO.xsd"),
    ];
    element(w, "OpenSCENARIO", &root, |w| {
        file_header(w, e)?;
        parameters(w, e)?;
        empty(w, "CatalogLocations", &[])?;
        empty(w, "RoadNetwork", &[])?;
        element(w, "Entities", &[], |w| {
            e.entities.iter().try_for_each(|x| scenario_object(w, x))
        })?;
        storyboard(w, e)
    })
}

fn file_header(w: &mut W, e: &Exported) -> Io {
    let p = &e.provenance;
    let description = format!(
        "drfsearch critical scenario: {} (sha256 {}), scene {}, start frame {}, {} steps, \
         combination {} of {} DRF agents ({}), ego policy {}, ego trajectory {}",
        p.dataset,
        p.dataset_sha256,
        p.scene,
        p.start_frame,
        p.steps,
        p.combination,
        p.agents.len(),
        p.behaviours(),
        p.policy,
        p.ego_trajectory.as_str()
    );
    let author = format!("drfsearch {}", p.project_version);
    empty(
        w,
        "FileHeader",
        &[
            ("revMajor", "1"),
            ("revMinor", "2"),
            ("date", &p.created),
            ("description", &description),
            ("author", &author),
        ],
    )
}

/// The provenance as parameters, in the order a reader sees them.
pub fn provenance_parameters(e: &Exported) -> Vec<(&'static str, &'static str, String)> {
    let p = &e.provenance;
    let agents: Vec<String> = p.agents.iter().map(ToString::to_string).collect();
    let behaviours: Vec<&str> = (0..p.agents.len())
        .map(|i| {
            if p.aggressive(i) {
                "aggressive"
            } else {
                "cautious"
            }
        })
        .collect();
    vec![
        ("drfsearch_dataset", "string", p.dataset.clone()),
        (
            "drfsearch_dataset_sha256",
            "string",
            p.dataset_sha256.clone(),
        ),
        ("drfsearch_scene", "unsignedInt", p.scene.to_string()),
        (
            "drfsearch_start_frame",
            "unsignedInt",
            p.start_frame.to_string(),
        ),
        ("drfsearch_steps", "unsignedInt", p.steps.to_string()),
        ("drfsearch_combination", "string", p.combination.to_string()),
        ("drfsearch_drf_agents", "string", agents.join(",")),
        ("drfsearch_behaviours", "string", behaviours.join(",")),
        ("drfsearch_policy", "string", p.policy.clone()),
        (
            "drfsearch_ego_trajectory",
            "string",
            p.ego_trajectory.as_str().to_string(),
        ),
        ("drfsearch_version", "string", p.project_version.clone()),
    ]
}

fn parameters(w: &mut W, e: &Exported) -> Io {
    element(w, "ParameterDeclarations", &[], |w| {
        provenance_parameters(e)
            .iter()
            .try_for_each(|(name, kind, value)| {
                empty(
                    w,
                    "ParameterDeclaration",
                    &[("name", name), ("parameterType", kind), ("value", value)],
                )
            })
    })
}

/// The entity's box and class as it is declared (the first state's dimensions: an entity's
/// box is fixed in OpenSCENARIO).
fn scenario_object(w: &mut W, x: &Entity) -> Io {
    let name = entity_name(x);
    let Some((_, first)) = x.first() else {
        return Ok(());
    };
    let bbox = |w: &mut W| -> Io {
        element(w, "BoundingBox", &[], |w| {
            empty(
                w,
                "Center",
                &[("x", "0"), ("y", "0"), ("z", &num(x.height / 2.0))],
            )?;
            empty(
                w,
                "Dimensions",
                &[
                    ("width", &num(first.width)),
                    ("length", &num(first.length)),
                    ("height", &num(x.height)),
                ],
            )
        })
    };
    let properties = |w: &mut W| -> Io {
        element(w, "Properties", &[], |w| {
            let track = x.track.map(|t| t.to_string());
            let props = [
                Some(("drfsearch_role", x.role.as_str())),
                Some(("drfsearch_class", x.class.as_str())),
                track.as_deref().map(|t| ("drfsearch_track", t)),
            ];
            props
                .into_iter()
                .flatten()
                .try_for_each(|(k, v)| empty(w, "Property", &[("name", k), ("value", v)]))
        })
    };
    element(
        w,
        "ScenarioObject",
        &[("name", &name)],
        |w| match vehicle_category(x.class) {
            Some(category) => {
                let attrs = [("name", name.as_str()), ("vehicleCategory", category)];
                element(w, "Vehicle", &attrs, |w| {
                    bbox(w)?;
                    empty(
                        w,
                        "Performance",
                        &[
                            ("maxSpeed", "70"),
                            ("maxAcceleration", "10"),
                            ("maxDeceleration", "10"),
                        ],
                    )?;
                    axles(w, first)?;
                    properties(w)
                })
            }
            None if x.class == AgentClass::Pedestrian => {
                let attrs = [
                    ("name", name.as_str()),
                    ("mass", "80"),
                    ("pedestrianCategory", "pedestrian"),
                ];
                element(w, "Pedestrian", &attrs, |w| {
                    bbox(w)?;
                    properties(w)
                })
            }
            None => {
                let attrs = [
                    ("name", name.as_str()),
                    ("mass", "100"),
                    ("miscObjectCategory", "none"),
                ];
                element(w, "MiscObject", &attrs, |w| {
                    bbox(w)?;
                    properties(w)
                })
            }
        },
    )
}

/// The OpenSCENARIO vehicle category of a Lyft class; `None` for pedestrians and unknown
/// objects (declared as `Pedestrian` and `MiscObject`).
pub fn vehicle_category(class: AgentClass) -> Option<&'static str> {
    Some(match class {
        AgentClass::Car | AgentClass::OtherVehicle => "car",
        AgentClass::Van => "van",
        AgentClass::Bus => "bus",
        AgentClass::Truck => "truck",
        AgentClass::Bicycle | AgentClass::Cyclist => "bicycle",
        AgentClass::Motorcycle | AgentClass::Motorcyclist => "motorbike",
        AgentClass::Pedestrian | AgentClass::Unknown => return None,
    })
}

/// Axles 30 % of the length ahead of and behind the box centre (the entity's reference point).
fn axles(w: &mut W, s: &State) -> Io {
    element(w, "Axles", &[], |w| {
        [("FrontAxle", 0.3, 0.5), ("RearAxle", -0.3, 0.0)]
            .into_iter()
            .try_for_each(|(tag, x, steering)| {
                empty(
                    w,
                    tag,
                    &[
                        ("maxSteering", &num(steering)),
                        ("wheelDiameter", "0.7"),
                        ("trackWidth", &num(s.width * 0.85)),
                        ("positionX", &num(x * s.length)),
                        ("positionZ", "0.35"),
                    ],
                )
            })
    })
}

fn world_position(w: &mut W, s: &State) -> Io {
    element(w, "Position", &[], |w| {
        empty(
            w,
            "WorldPosition",
            &[
                ("x", &num(s.x)),
                ("y", &num(s.y)),
                ("z", "0"),
                ("h", &num(s.yaw)),
            ],
        )
    })
}

/// Adds the entity at `add`, or deletes it.
fn entity_action(w: &mut W, name: &str, add: Option<&State>) -> Io {
    element(w, "GlobalAction", &[], |w| {
        element(w, "EntityAction", &[("entityRef", name)], |w| match add {
            Some(s) => element(w, "AddEntityAction", &[], |w| world_position(w, s)),
            None => empty(w, "DeleteEntityAction", &[]),
        })
    })
}

/// A trigger that fires once simulation time passes `t` seconds by `rule`.
fn time_trigger(w: &mut W, tag: &str, rule: &str, t: f64) -> Io {
    nested(w, &[tag, "ConditionGroup"], |w| {
        let condition = [
            ("name", "simulation time"),
            ("delay", "0"),
            ("conditionEdge", "none"),
        ];
        element(w, "Condition", &condition, |w| {
            nested(w, &["ByValueCondition"], |w| {
                empty(
                    w,
                    "SimulationTimeCondition",
                    &[("value", &num(t)), ("rule", rule)],
                )
            })
        })
    })
}

fn storyboard(w: &mut W, e: &Exported) -> Io {
    let present: Vec<&Entity> = e.entities.iter().filter(|x| x.first().is_some()).collect();
    element(w, "Storyboard", &[], |w| {
        nested(w, &["Init", "Actions"], |w| {
            for x in present.iter().filter(|x| x.states[0].is_none()) {
                entity_action(w, &entity_name(x), None)?;
            }
            for x in &present {
                if let Some(s) = &x.states[0] {
                    element(w, "Private", &[("entityRef", &entity_name(x))], |w| {
                        nested(w, &["PrivateAction", "TeleportAction"], |w| {
                            world_position(w, s)
                        })
                    })?;
                }
            }
            Ok(())
        })?;
        element(w, "Story", &[("name", "replay")], |w| {
            element(w, "Act", &[("name", "replay")], |w| {
                present.iter().try_for_each(|x| maneuver_group(w, e, x))?;
                time_trigger(w, "StartTrigger", "greaterOrEqual", 0.0)
            })
        })?;
        time_trigger(w, "StopTrigger", "greaterThan", e.time(e.provenance.steps))
    })
}

/// The entity's events: added at its first frame (when not in the first), following its
/// trajectory, deleted one step after its last frame (when before the end).
fn maneuver_group(w: &mut W, e: &Exported, x: &Entity) -> Io {
    let name = entity_name(x);
    let Some((first, first_state)) = x.first() else {
        return Ok(());
    };
    let last = x.last_step().unwrap_or(first);
    let vertices: Vec<(usize, &State)> = x
        .states
        .iter()
        .enumerate()
        .filter_map(|(t, s)| s.as_ref().map(|s| (t, s)))
        .collect();
    let event = |w: &mut W, what: &str, at: f64, action: &dyn Fn(&mut W) -> Io| -> Io {
        element(
            w,
            "Event",
            &[("name", what), ("priority", "parallel")],
            |w| {
                element(w, "Action", &[("name", what)], |w| action(w))?;
                time_trigger(w, "StartTrigger", "greaterOrEqual", at)
            },
        )
    };
    let group = [("name", name.as_str()), ("maximumExecutionCount", "1")];
    element(w, "ManeuverGroup", &group, |w| {
        element(w, "Actors", &[("selectTriggeringEntities", "false")], |w| {
            empty(w, "EntityRef", &[("entityRef", &name)])
        })?;
        element(w, "Maneuver", &[("name", &name)], |w| {
            if first > 0 {
                event(w, "add", e.time(first), &|w| {
                    entity_action(w, &name, Some(first_state))
                })?;
            }
            if vertices.len() >= 2 {
                event(w, "follow", e.time(first), &|w| {
                    follow_trajectory(w, e, &name, &vertices)
                })?;
            }
            if last < e.provenance.steps {
                event(w, "delete", e.time(last + 1), &|w| {
                    entity_action(w, &name, None)
                })?;
            }
            Ok(())
        })
    })
}

fn follow_trajectory(w: &mut W, e: &Exported, name: &str, vertices: &[(usize, &State)]) -> Io {
    nested(
        w,
        &["PrivateAction", "RoutingAction", "FollowTrajectoryAction"],
        |w| {
            element(w, "TrajectoryRef", &[], |w| {
                element(
                    w,
                    "Trajectory",
                    &[("name", name), ("closed", "false")],
                    |w| {
                        nested(w, &["Shape", "Polyline"], |w| {
                            vertices.iter().try_for_each(|(t, s)| {
                                element(w, "Vertex", &[("time", &num(e.time(*t)))], |w| {
                                    world_position(w, s)
                                })
                            })
                        })
                    },
                )
            })?;
            let timing = [
                ("domainAbsoluteRelative", "absolute"),
                ("scale", "1"),
                ("offset", "0"),
            ];
            nested(w, &["TimeReference"], |w| empty(w, "Timing", &timing))?;
            empty(
                w,
                "TrajectoryFollowingMode",
                &[("followingMode", "position")],
            )
        },
    )
}

/// One vertex read back: simulation time (s), x, y, heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    pub time: f64,
    pub x: f64,
    pub y: f64,
    pub h: f64,
}

/// Every trajectory of a document, by name, in vertex order, and the document's parameters.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReadBack {
    pub trajectories: BTreeMap<String, Vec<Vertex>>,
    pub parameters: BTreeMap<String, String>,
    /// The first-frame position of every entity placed by a `TeleportAction` or added by an
    /// `AddEntityAction`.
    pub placed: BTreeMap<String, Vertex>,
}

/// Reads back what [`to_string`] wrote (for round-trip tests and tools that want the poses).
pub fn read_trajectories(xml: &str) -> Result<ReadBack, ExportError> {
    let bad = |message: String| ExportError::Read {
        what: "OpenSCENARIO",
        message,
    };
    let mut reader = quick_xml::Reader::from_str(xml);
    let mut out = ReadBack::default();
    let mut current: Option<String> = None;
    let mut vertex_time: Option<f64> = None;
    // The entity a Private or EntityAction places, until its position is read.
    let mut placing: Option<String> = None;
    let attr = |e: &quick_xml::events::BytesStart<'_>,
                name: &str|
     -> Result<Option<String>, ExportError> {
        for a in e.attributes() {
            let a = a.map_err(|err| bad(err.to_string()))?;
            if a.key.as_ref() == name {
                let v = a
                    .normalized_value(quick_xml::XmlVersion::Explicit1_0)
                    .map_err(|err| bad(err.to_string()))?
                    .into_owned();
                return Ok(Some(v));
            }
        }
        Ok(None)
    };
    let number = |e: &quick_xml::events::BytesStart<'_>, name: &str| -> Result<f64, ExportError> {
        attr(e, name)?
            .ok_or_else(|| bad(format!("WorldPosition without {name}")))?
            .parse::<f64>()
            .map_err(|err| bad(format!("{name}: {err}")))
    };
    loop {
        let ev = reader.read_event().map_err(|err| bad(err.to_string()))?;
        match ev {
            Event::Eof => break,
            Event::Start(ref e) | Event::Empty(ref e) => match e.name().as_ref() {
                "Trajectory" => current = attr(e, "name")?,
                "Vertex" => {
                    vertex_time = attr(e, "time")?
                        .map(|t| t.parse::<f64>())
                        .transpose()
                        .map_err(|err| bad(format!("Vertex time: {err}")))?
                }
                "Private" | "EntityAction" => placing = attr(e, "entityRef")?,
                "DeleteEntityAction" => placing = None,
                "ParameterDeclaration" => {
                    if let (Some(n), Some(v)) = (attr(e, "name")?, attr(e, "value")?) {
                        out.parameters.insert(n, v);
                    }
                }
                "WorldPosition" => {
                    let v = Vertex {
                        time: vertex_time.unwrap_or(0.0),
                        x: number(e, "x")?,
                        y: number(e, "y")?,
                        h: number(e, "h")?,
                    };
                    match (&current, vertex_time) {
                        (Some(name), Some(_)) => {
                            out.trajectories.entry(name.clone()).or_default().push(v)
                        }
                        _ => {
                            if let Some(name) = placing.take() {
                                out.placed.insert(name, v);
                            }
                        }
                    }
                }
                _ => {}
            },
            Event::End(ref e) => match e.name().as_ref() {
                "Trajectory" => current = None,
                "Vertex" => vertex_time = None,
                _ => {}
            },
            _ => {}
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EgoTrajectory;
    use crate::testing::exported;

    /// Every pose of every entity reads back exactly, at its step's time, and the provenance
    /// reads back from the parameters.
    #[test]
    fn every_pose_reads_back_exactly() {
        let e = exported(EgoTrajectory::Simulated);
        let xml = to_string(&e).expect("xml");
        assert!(xml.starts_with("<?xml version=\"1.0\" encoding=\"UTF-8\"?>"));
        let back = read_trajectories(&xml).expect("read");
        let mut checked = 0;
        for x in &e.entities {
            let name = entity_name(x);
            let want: Vec<Vertex> = x
                .states
                .iter()
                .enumerate()
                .filter_map(|(t, s)| {
                    s.map(|s| Vertex {
                        time: e.time(t),
                        x: s.x,
                        y: s.y,
                        h: s.yaw,
                    })
                })
                .collect();
            if want.len() >= 2 {
                assert_eq!(back.trajectories.get(&name), Some(&want), "{name}");
                checked += 1;
            }
            let (first, s) = x.first().expect("present");
            let placed = back.placed.get(&name).expect("placed");
            assert_eq!((placed.x, placed.y, placed.h), (s.x, s.y, s.yaw), "{name}");
            assert_eq!(first == 0, x.states[0].is_some());
        }
        assert!(checked > 3, "{checked} trajectories");
        assert_eq!(back.parameters["drfsearch_combination"], "5");
        assert_eq!(
            back.parameters["drfsearch_behaviours"],
            "aggressive,cautious,aggressive"
        );
        assert_eq!(back.parameters["drfsearch_ego_trajectory"], "simulated");
    }

    #[test]
    fn classes_map_to_openscenario_categories() {
        assert_eq!(vehicle_category(AgentClass::Car), Some("car"));
        assert_eq!(vehicle_category(AgentClass::Cyclist), Some("bicycle"));
        assert_eq!(vehicle_category(AgentClass::Pedestrian), None);
    }
}
