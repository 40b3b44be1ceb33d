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

fn write_document(w: &mut W, e: &Exported) -> Io {
    w.write_event(Event::Decl(BytesDecl::new("1.0", Some("UTF-8"), None)))?;
    w.create_element("OpenSCENARIO")
        .with_attribute(("xmlns:xsi", "http://www.w3.org/2001/XMLSchema-instance"))
        .with_attribute(("xsi:noNamespaceSchemaLocation", "OpenSCENARIO.xsd"))
        .write_inner_content(|w| {
            file_header(w, e)?;
            parameters(w, e)?;
            w.create_element("CatalogLocations").write_empty()?;
            w.create_element("RoadNetwork").write_empty()?;
            w.create_element("Entities").write_inner_content(|w| {
                e.entities.iter().try_for_each(|x| scenario_object(w, x))
            })?;
            storyboard(w, e)?;
            Ok(())
        })?;
    Ok(())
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
    w.create_element("FileHeader")
        .with_attribute(("revMajor", "1"))
        .with_attribute(("revMinor", "2"))
        .with_attribute(("date", p.created.as_str()))
        .with_attribute(("description", description.as_str()))
        .with_attribute((
            "author",
            format!("drfsearch {}", p.project_version).as_str(),
        ))
        .write_empty()?;
    Ok(())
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
    w.create_element("ParameterDeclarations")
        .write_inner_content(|w| {
            for (name, kind, value) in provenance_parameters(e) {
                w.create_element("ParameterDeclaration")
                    .with_attribute(("name", name))
                    .with_attribute(("parameterType", kind))
                    .with_attribute(("value", value.as_str()))
                    .write_empty()?;
            }
            Ok(())
        })?;
    Ok(())
}

/// The entity's box and class as it is declared (the first state's dimensions: an entity's
/// box is fixed in OpenSCENARIO).
fn scenario_object(w: &mut W, x: &Entity) -> Io {
    let name = entity_name(x);
    let Some((_, first)) = x.first() else {
        return Ok(());
    };
    let bbox = |w: &mut W| -> Io {
        w.create_element("BoundingBox").write_inner_content(|w| {
            w.create_element("Center")
                .with_attribute(("x", "0"))
                .with_attribute(("y", "0"))
                .with_attribute(("z", num(x.height / 2.0).as_str()))
                .write_empty()?;
            w.create_element("Dimensions")
                .with_attribute(("width", num(first.width).as_str()))
                .with_attribute(("length", num(first.length).as_str()))
                .with_attribute(("height", num(x.height).as_str()))
                .write_empty()?;
            Ok(())
        })?;
        Ok(())
    };
    let properties = |w: &mut W| -> Io {
        w.create_element("Properties").write_inner_content(|w| {
            let mut props = vec![
                ("drfsearch_role", x.role.as_str().to_string()),
                ("drfsearch_class", x.class.as_str().to_string()),
            ];
            if let Some(t) = x.track {
                props.push(("drfsearch_track", t.to_string()));
            }
            for (k, v) in props {
                w.create_element("Property")
                    .with_attribute(("name", k))
                    .with_attribute(("value", v.as_str()))
                    .write_empty()?;
            }
            Ok(())
        })?;
        Ok(())
    };
    w.create_element("ScenarioObject")
        .with_attribute(("name", name.as_str()))
        .write_inner_content(|w| {
            match vehicle_category(x.class) {
                Some(category) => {
                    w.create_element("Vehicle")
                        .with_attribute(("name", name.as_str()))
                        .with_attribute(("vehicleCategory", category))
                        .write_inner_content(|w| {
                            bbox(w)?;
                            w.create_element("Performance")
                                .with_attribute(("maxSpeed", "70"))
                                .with_attribute(("maxAcceleration", "10"))
                                .with_attribute(("maxDeceleration", "10"))
                                .write_empty()?;
                            axles(w, first)?;
                            properties(w)
                        })?;
                }
                None if x.class == AgentClass::Pedestrian => {
                    w.create_element("Pedestrian")
                        .with_attribute(("name", name.as_str()))
                        .with_attribute(("mass", "80"))
                        .with_attribute(("pedestrianCategory", "pedestrian"))
                        .write_inner_content(|w| {
                            bbox(w)?;
                            properties(w)
                        })?;
                }
                None => {
                    w.create_element("MiscObject")
                        .with_attribute(("name", name.as_str()))
                        .with_attribute(("mass", "100"))
                        .with_attribute(("miscObjectCategory", "none"))
                        .write_inner_content(|w| {
                            bbox(w)?;
                            properties(w)
                        })?;
                }
            }
            Ok(())
        })?;
    Ok(())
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
    w.create_element("Axles").write_inner_content(|w| {
        for (tag, x, steering) in [("FrontAxle", 0.3, 0.5), ("RearAxle", -0.3, 0.0)] {
            w.create_element(tag)
                .with_attribute(("maxSteering", num(steering).as_str()))
                .with_attribute(("wheelDiameter", "0.7"))
                .with_attribute(("trackWidth", num(s.width * 0.85).as_str()))
                .with_attribute(("positionX", num(x * s.length).as_str()))
                .with_attribute(("positionZ", "0.35"))
                .write_empty()?;
        }
        Ok(())
    })?;
    Ok(())
}

fn world_position(w: &mut W, s: &State) -> Io {
    w.create_element("Position").write_inner_content(|w| {
        w.create_element("WorldPosition")
            .with_attribute(("x", num(s.x).as_str()))
            .with_attribute(("y", num(s.y).as_str()))
            .with_attribute(("z", "0"))
            .with_attribute(("h", num(s.yaw).as_str()))
            .write_empty()?;
        Ok(())
    })?;
    Ok(())
}

fn entity_action(w: &mut W, name: &str, add: Option<&State>) -> Io {
    w.create_element("GlobalAction").write_inner_content(|w| {
        w.create_element("EntityAction")
            .with_attribute(("entityRef", name))
            .write_inner_content(|w| {
                match add {
                    Some(s) => {
                        w.create_element("AddEntityAction")
                            .write_inner_content(|w| world_position(w, s))?;
                    }
                    None => {
                        w.create_element("DeleteEntityAction").write_empty()?;
                    }
                }
                Ok(())
            })?;
        Ok(())
    })?;
    Ok(())
}

/// A trigger that fires once simulation time reaches `t` seconds.
fn time_trigger(w: &mut W, tag: &str, rule: &str, t: f64) -> Io {
    w.create_element(tag).write_inner_content(|w| {
        w.create_element("ConditionGroup")
            .write_inner_content(|w| {
                w.create_element("Condition")
                    .with_attribute(("name", "simulation time"))
                    .with_attribute(("delay", "0"))
                    .with_attribute(("conditionEdge", "none"))
                    .write_inner_content(|w| {
                        w.create_element("ByValueCondition")
                            .write_inner_content(|w| {
                                w.create_element("SimulationTimeCondition")
                                    .with_attribute(("value", num(t).as_str()))
                                    .with_attribute(("rule", rule))
                                    .write_empty()?;
                                Ok(())
                            })?;
                        Ok(())
                    })?;
                Ok(())
            })?;
        Ok(())
    })?;
    Ok(())
}

fn storyboard(w: &mut W, e: &Exported) -> Io {
    let present: Vec<&Entity> = e.entities.iter().filter(|x| x.first().is_some()).collect();
    w.create_element("Storyboard").write_inner_content(|w| {
        w.create_element("Init").write_inner_content(|w| {
            w.create_element("Actions").write_inner_content(|w| {
                for x in present.iter().filter(|x| x.states[0].is_none()) {
                    entity_action(w, &entity_name(x), None)?;
                }
                for x in present.iter() {
                    if let Some(s) = &x.states[0] {
                        w.create_element("Private")
                            .with_attribute(("entityRef", entity_name(x).as_str()))
                            .write_inner_content(|w| {
                                w.create_element("PrivateAction").write_inner_content(|w| {
                                    w.create_element("TeleportAction")
                                        .write_inner_content(|w| world_position(w, s))?;
                                    Ok(())
                                })?;
                                Ok(())
                            })?;
                    }
                }
                Ok(())
            })?;
            Ok(())
        })?;
        w.create_element("Story")
            .with_attribute(("name", "replay"))
            .write_inner_content(|w| {
                w.create_element("Act")
                    .with_attribute(("name", "replay"))
                    .write_inner_content(|w| {
                        for x in &present {
                            maneuver_group(w, e, x)?;
                        }
                        time_trigger(w, "StartTrigger", "greaterOrEqual", 0.0)
                    })?;
                Ok(())
            })?;
        let end = e.time(e.provenance.steps);
        time_trigger(w, "StopTrigger", "greaterThan", end)
    })?;
    Ok(())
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
        w.create_element("Event")
            .with_attribute(("name", what))
            .with_attribute(("priority", "parallel"))
            .write_inner_content(|w| {
                w.create_element("Action")
                    .with_attribute(("name", what))
                    .write_inner_content(|w| action(w))?;
                time_trigger(w, "StartTrigger", "greaterOrEqual", at)
            })?;
        Ok(())
    };
    w.create_element("ManeuverGroup")
        .with_attribute(("name", name.as_str()))
        .with_attribute(("maximumExecutionCount", "1"))
        .write_inner_content(|w| {
            w.create_element("Actors")
                .with_attribute(("selectTriggeringEntities", "false"))
                .write_inner_content(|w| {
                    w.create_element("EntityRef")
                        .with_attribute(("entityRef", name.as_str()))
                        .write_empty()?;
                    Ok(())
                })?;
            w.create_element("Maneuver")
                .with_attribute(("name", name.as_str()))
                .write_inner_content(|w| {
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
                })?;
            Ok(())
        })?;
    Ok(())
}

fn follow_trajectory(w: &mut W, e: &Exported, name: &str, vertices: &[(usize, &State)]) -> Io {
    w.create_element("PrivateAction").write_inner_content(|w| {
        w.create_element("RoutingAction").write_inner_content(|w| {
            w.create_element("FollowTrajectoryAction")
                .write_inner_content(|w| {
                    w.create_element("TrajectoryRef").write_inner_content(|w| {
                        w.create_element("Trajectory")
                            .with_attribute(("name", name))
                            .with_attribute(("closed", "false"))
                            .write_inner_content(|w| {
                                w.create_element("Shape").write_inner_content(|w| {
                                    w.create_element("Polyline").write_inner_content(|w| {
                                        for (t, s) in vertices {
                                            w.create_element("Vertex")
                                                .with_attribute(("time", num(e.time(*t)).as_str()))
                                                .write_inner_content(|w| world_position(w, s))?;
                                        }
                                        Ok(())
                                    })?;
                                    Ok(())
                                })?;
                                Ok(())
                            })?;
                        Ok(())
                    })?;
                    w.create_element("TimeReference").write_inner_content(|w| {
                        w.create_element("Timing")
                            .with_attribute(("domainAbsoluteRelative", "absolute"))
                            .with_attribute(("scale", "1"))
                            .with_attribute(("offset", "0"))
                            .write_empty()?;
                        Ok(())
                    })?;
                    w.create_element("TrajectoryFollowingMode")
                        .with_attribute(("followingMode", "position"))
                        .write_empty()?;
                    Ok(())
                })?;
            Ok(())
        })?;
        Ok(())
    })?;
    Ok(())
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
