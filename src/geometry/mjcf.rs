//! MJCF frame chains: the static poses of cameras, sites and bodies in a MuJoCo model (the
//! per-demo `model_file` of LIBERO), and rigid offsets between an element and a body it is
//! mounted on (e.g. the wrist camera and the grip site relative to `robot0_right_hand`).
//!
//! Supported: `<compiler angle eulerseq>`, nested `<body>` and `<frame>`, `pos`, and every MuJoCo
//! orientation form (`quat`, `axisangle`, `euler`, `xyaxes`, `zaxis`), camera `fovy`. Anything that
//! would change a pose we rely on and is not modelled here (camera tracking modes, camera intrinsics
//! given by `focal`/`sensorsize`, `<include>`, defaults that set camera or site poses) is an
//! error, never silently ignored.
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::rotation::{from_axis_and_angle, quat_wxyz};

/// What went wrong reading an MJCF model.
#[derive(Debug, thiserror::Error)]
pub enum MjcfError {
    #[error("MJCF is not well-formed XML: {0}")]
    Xml(#[from] roxmltree::Error),
    #[error("MJCF has no <worldbody>")]
    NoWorldbody,
    #[error("MJCF has no {kind} named '{name}' (found: {available})")]
    NotFound {
        kind: &'static str,
        name: String,
        available: String,
    },
    #[error("MJCF line {line}: <{element}> attribute {attr}=\"{value}\": {reason}")]
    BadAttribute {
        line: u32,
        element: String,
        attr: String,
        value: String,
        reason: String,
    },
    #[error("MJCF line {line}: {what} is not supported here")]
    Unsupported { line: u32, what: String },
    #[error("MJCF: {element} is not rigidly attached to {relative_to}: body '{moving}' has a joint or is a mocap body")]
    NotRigid {
        element: String,
        relative_to: String,
        moving: String,
    },
}

/// Kinds of MJCF elements whose frames we track.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    World,
    Body,
    Frame,
    Camera,
    Site,
}

impl Kind {
    fn label(self) -> &'static str {
        match self {
            Kind::World => "worldbody",
            Kind::Body => "body",
            Kind::Frame => "frame",
            Kind::Camera => "camera",
            Kind::Site => "site",
        }
    }
}

#[derive(Debug, Clone)]
struct Node {
    kind: Kind,
    name: Option<String>,
    parent: Option<usize>,
    /// Pose in the parent's frame.
    local: Isometry3<f64>,
    /// A body with a joint, freejoint or `mocap="true"`: it moves relative to its parent.
    moves: bool,
    fovy: f64,
}

/// Where a camera is mounted.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraMount {
    /// Fixed in the world: its pose (MuJoCo camera axes) never changes.
    Fixed { world_from_cam: Isometry3<f64> },
    /// Rigidly mounted on a moving body; its pose is that body's pose composed with this offset.
    OnBody {
        body: String,
        body_from_cam: Isometry3<f64>,
    },
}

/// A camera of the model.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    pub name: String,
    /// Vertical field of view, degrees.
    pub fovy_deg: f64,
    pub mount: CameraMount,
}

/// A parsed MJCF model (frames only).
#[derive(Debug, Clone)]
pub struct Mjcf {
    nodes: Vec<Node>,
}

struct Compiler {
    radians: bool,
    eulerseq: Vec<char>,
}

/// The `<compiler>` settings the poses depend on, refusing what the parser does not follow
/// (`<include>`, defaults that set camera or site poses).
fn read_compiler(
    root: roxmltree::Node,
    line: &dyn Fn(roxmltree::Node) -> u32,
) -> Result<Compiler, MjcfError> {
    let mut compiler = Compiler {
        radians: false, // MuJoCo's default angle unit is degrees.
        eulerseq: vec!['x', 'y', 'z'],
    };
    for el in root.descendants().filter(|n| n.is_element()) {
        match el.tag_name().name() {
            "include" => {
                return Err(MjcfError::Unsupported {
                    line: line(el),
                    what: "<include> (pass the fully expanded model)".into(),
                })
            }
            "compiler" => {
                if let Some(a) = el.attribute("angle") {
                    compiler.radians = match a {
                        "radian" => true,
                        "degree" => false,
                        _ => return Err(bad(line(el), el, "angle", a, "expected radian|degree")),
                    };
                }
                if let Some(s) = el.attribute("eulerseq") {
                    let seq: Vec<char> = s.chars().collect();
                    if seq.len() != 3 || !seq.iter().all(|c| "xyzXYZ".contains(*c)) {
                        return Err(bad(line(el), el, "eulerseq", s, "expected 3 of xyzXYZ"));
                    }
                    compiler.eulerseq = seq;
                }
            }
            "default" => {
                for d in el.children().filter(|n| n.is_element()) {
                    let tag = d.tag_name().name();
                    let sets_pose = [
                        "pos",
                        "quat",
                        "axisangle",
                        "euler",
                        "xyaxes",
                        "zaxis",
                        "fovy",
                    ]
                    .iter()
                    .any(|a| d.attribute(*a).is_some());
                    if (tag == "camera" || tag == "site") && sets_pose {
                        return Err(MjcfError::Unsupported {
                            line: line(d),
                            what: format!("a <default> that sets the pose or fovy of a {tag}"),
                        });
                    }
                }
            }
            _ => {}
        }
    }
    Ok(compiler)
}

/// A fixed camera's fovy (degrees; MuJoCo's default 45), refusing other intrinsics.
fn camera_fovy(el: roxmltree::Node, ln: u32) -> Result<f64, MjcfError> {
    if let Some(mode) = el.attribute("mode") {
        if mode != "fixed" {
            return Err(MjcfError::Unsupported {
                line: ln,
                what: format!("camera mode=\"{mode}\" (only fixed cameras)"),
            });
        }
    }
    for a in [
        "focal",
        "focalpixel",
        "sensorsize",
        "principal",
        "principalpixel",
    ] {
        if el.attribute(a).is_some() {
            return Err(MjcfError::Unsupported {
                line: ln,
                what: format!("camera intrinsics from '{a}' (only fovy)"),
            });
        }
    }
    let Some(f) = el.attribute("fovy") else {
        return Ok(45.0);
    };
    let v = floats::<1>(el, ln, "fovy", f)?[0];
    if !(v > 0.0 && v < 180.0) {
        return Err(bad(ln, el, "fovy", f, "must be in (0, 180) degrees"));
    }
    Ok(v)
}

impl Mjcf {
    /// Parse an MJCF document.
    pub fn parse(xml: &str) -> Result<Self, MjcfError> {
        let doc = roxmltree::Document::parse(xml)?;
        let root = doc.root_element();
        let line = |n: roxmltree::Node| doc.text_pos_at(n.range().start).row;
        let compiler = read_compiler(root, &line)?;
        let world = root
            .children()
            .find(|n| n.has_tag_name("worldbody"))
            .ok_or(MjcfError::NoWorldbody)?;
        let mut nodes = vec![Node {
            kind: Kind::World,
            name: Some("world".into()),
            parent: None,
            local: Isometry3::identity(),
            moves: false,
            fovy: 45.0,
        }];
        // Depth-first walk; (xml node, index of its frame parent).
        let mut stack: Vec<(roxmltree::Node, usize)> = world
            .children()
            .filter(|n| n.is_element())
            .map(|n| (n, 0))
            .collect();
        stack.reverse();
        while let Some((el, parent)) = stack.pop() {
            let kind = match el.tag_name().name() {
                "body" => Kind::Body,
                "frame" => Kind::Frame,
                "camera" => Kind::Camera,
                "site" => Kind::Site,
                _ => continue,
            };
            let ln = line(el);
            let local = local_pose(el, ln, &compiler)?;
            let fovy = if kind == Kind::Camera {
                camera_fovy(el, ln)?
            } else {
                45.0
            };
            let moves = kind == Kind::Body
                && (el.attribute("mocap") == Some("true")
                    || el
                        .children()
                        .any(|c| c.has_tag_name("joint") || c.has_tag_name("freejoint")));
            let idx = nodes.len();
            nodes.push(Node {
                kind,
                name: el.attribute("name").map(str::to_owned),
                parent: Some(parent),
                local,
                moves,
                fovy,
            });
            if matches!(kind, Kind::Body | Kind::Frame) {
                let mut kids: Vec<_> = el
                    .children()
                    .filter(|n| n.is_element())
                    .map(|n| (n, idx))
                    .collect();
                kids.reverse();
                stack.extend(kids);
            }
        }
        Ok(Self { nodes })
    }

    fn find(&self, kind: Kind, name: &str) -> Result<usize, MjcfError> {
        self.nodes
            .iter()
            .position(|n| n.kind == kind && n.name.as_deref() == Some(name))
            .ok_or_else(|| {
                let mut names: Vec<&str> = self
                    .nodes
                    .iter()
                    .filter(|n| n.kind == kind)
                    .filter_map(|n| n.name.as_deref())
                    .collect();
                let more = names.len() > 12;
                names.truncate(12);
                MjcfError::NotFound {
                    kind: kind.label(),
                    name: name.to_owned(),
                    available: format!("{}{}", names.join(", "), if more { ", …" } else { "" }),
                }
            })
    }

    /// Pose of node `idx` in the frame of its ancestor `anc` (which must be an ancestor), or the
    /// name of the first moving body on the way.
    fn chain(&self, idx: usize, anc: usize) -> Result<Isometry3<f64>, Option<String>> {
        let mut pose = Isometry3::identity();
        let mut i = idx;
        while i != anc {
            let n = &self.nodes[i];
            if n.moves {
                return Err(Some(n.name.clone().unwrap_or_else(|| "(unnamed)".into())));
            }
            pose = n.local * pose;
            i = n.parent.ok_or(None)?;
        }
        Ok(pose)
    }

    fn label_of(&self, idx: usize) -> String {
        let n = &self.nodes[idx];
        format!(
            "{} '{}'",
            n.kind.label(),
            n.name.as_deref().unwrap_or("(unnamed)")
        )
    }

    fn rigid(&self, idx: usize, anc: usize) -> Result<Isometry3<f64>, MjcfError> {
        self.chain(idx, anc).map_err(|moving| match moving {
            Some(moving) => MjcfError::NotRigid {
                element: self.label_of(idx),
                relative_to: self.label_of(anc),
                moving,
            },
            None => MjcfError::NotRigid {
                element: self.label_of(idx),
                relative_to: self.label_of(anc),
                moving: "(not an ancestor)".into(),
            },
        })
    }

    /// World pose of a body that never moves (no joint on its chain), e.g. `robot0_base`.
    pub fn static_body_pose(&self, body: &str) -> Result<Isometry3<f64>, MjcfError> {
        let i = self.find(Kind::Body, body)?;
        self.rigid(i, 0)
    }

    /// Pose of a site in the frame of a body it is rigidly mounted on, e.g. the grip site in
    /// `robot0_right_hand`.
    pub fn site_in_body(&self, site: &str, body: &str) -> Result<Isometry3<f64>, MjcfError> {
        let s = self.find(Kind::Site, site)?;
        let b = self.find(Kind::Body, body)?;
        self.rigid(s, b)
    }

    /// A camera and its mount: fixed in the world when nothing on its chain moves, otherwise
    /// rigidly mounted on `moving_body` (an error when it is mounted elsewhere).
    pub fn camera(&self, name: &str, moving_body: &str) -> Result<CameraSpec, MjcfError> {
        let c = self.find(Kind::Camera, name)?;
        let fovy_deg = self.nodes[c].fovy;
        let mount = match self.chain(c, 0) {
            Ok(world_from_cam) => CameraMount::Fixed { world_from_cam },
            Err(_) => {
                let b = self.find(Kind::Body, moving_body)?;
                CameraMount::OnBody {
                    body: moving_body.to_owned(),
                    body_from_cam: self.rigid(c, b)?,
                }
            }
        };
        Ok(CameraSpec {
            name: name.to_owned(),
            fovy_deg,
            mount,
        })
    }

    /// Names of all cameras in the model, in document order.
    pub fn camera_names(&self) -> Vec<&str> {
        self.nodes
            .iter()
            .filter(|n| n.kind == Kind::Camera)
            .filter_map(|n| n.name.as_deref())
            .collect()
    }
}

fn bad(line: u32, el: roxmltree::Node, attr: &str, value: &str, reason: &str) -> MjcfError {
    MjcfError::BadAttribute {
        line,
        element: format!(
            "{}{}",
            el.tag_name().name(),
            el.attribute("name")
                .map(|n| format!(" name=\"{n}\""))
                .unwrap_or_default()
        ),
        attr: attr.into(),
        value: value.into(),
        reason: reason.into(),
    }
}

fn floats<const N: usize>(
    el: roxmltree::Node,
    line: u32,
    attr: &str,
    s: &str,
) -> Result<[f64; N], MjcfError> {
    let mut out = [0.0; N];
    let mut it = s.split_whitespace();
    for o in out.iter_mut() {
        let tok = it
            .next()
            .ok_or_else(|| bad(line, el, attr, s, &format!("expected {N} numbers")))?;
        *o = tok
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| {
                bad(
                    line,
                    el,
                    attr,
                    s,
                    &format!("'{tok}' is not a finite number"),
                )
            })?;
    }
    if it.next().is_some() {
        return Err(bad(line, el, attr, s, &format!("expected {N} numbers")));
    }
    Ok(out)
}

fn local_pose(
    el: roxmltree::Node,
    line: u32,
    compiler: &Compiler,
) -> Result<Isometry3<f64>, MjcfError> {
    let pos = match el.attribute("pos") {
        Some(p) => Vector3::from(floats::<3>(el, line, "pos", p)?),
        None => Vector3::zeros(),
    };
    let forms = ["quat", "axisangle", "euler", "xyaxes", "zaxis"];
    let given: Vec<&str> = forms
        .iter()
        .copied()
        .filter(|a| el.attribute(*a).is_some())
        .collect();
    if given.len() > 1 {
        return Err(MjcfError::Unsupported {
            line,
            what: format!("more than one orientation attribute ({})", given.join(", ")),
        });
    }
    let angle = |a: f64| if compiler.radians { a } else { a.to_radians() };
    let rot: UnitQuaternion<f64> = match given.first().copied() {
        None => UnitQuaternion::identity(),
        Some(attr) => {
            let s = el.attribute(attr).unwrap_or_default();
            match attr {
                "quat" => quat_wxyz(floats::<4>(el, line, attr, s)?)
                    .ok_or_else(|| bad(line, el, attr, s, "zero quaternion"))?,
                "axisangle" => {
                    let v = floats::<4>(el, line, attr, s)?;
                    let r = from_axis_and_angle(Vector3::new(v[0], v[1], v[2]), angle(v[3]))
                        .ok_or_else(|| bad(line, el, attr, s, "zero axis"))?;
                    UnitQuaternion::from_rotation_matrix(&r)
                }
                "euler" => {
                    let v = floats::<3>(el, line, attr, s)?;
                    let mut r = Rotation3::identity();
                    for (c, a) in compiler.eulerseq.iter().zip(v) {
                        let axis = match c.to_ascii_lowercase() {
                            'x' => Vector3::x(),
                            'y' => Vector3::y(),
                            _ => Vector3::z(),
                        };
                        let step = from_axis_and_angle(axis, angle(a))
                            .ok_or_else(|| bad(line, el, attr, s, "bad axis"))?;
                        // Lower case: axes rotate with the frame (intrinsic); upper case: fixed.
                        r = if c.is_ascii_lowercase() {
                            r * step
                        } else {
                            step * r
                        };
                    }
                    UnitQuaternion::from_rotation_matrix(&r)
                }
                "xyaxes" => {
                    let v = floats::<6>(el, line, attr, s)?;
                    let x = Vector3::new(v[0], v[1], v[2])
                        .try_normalize(1e-12)
                        .ok_or_else(|| bad(line, el, attr, s, "zero x axis"))?;
                    let y = Vector3::new(v[3], v[4], v[5]);
                    let y = (y - x * x.dot(&y))
                        .try_normalize(1e-12)
                        .ok_or_else(|| bad(line, el, attr, s, "y axis parallel to x"))?;
                    let m = Matrix3::from_columns(&[x, y, x.cross(&y)]);
                    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
                }
                _ => {
                    let v = floats::<3>(el, line, attr, s)?;
                    let z = Vector3::new(v[0], v[1], v[2])
                        .try_normalize(1e-12)
                        .ok_or_else(|| bad(line, el, attr, s, "zero axis"))?;
                    UnitQuaternion::rotation_between(&Vector3::z(), &z).unwrap_or_else(|| {
                        // Exactly opposite: MuJoCo rotates by π about x.
                        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                    })
                }
            }
        }
    };
    Ok(Isometry3::from_parts(Translation3::from(pos), rot))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MODEL: &str = r#"<mujoco model="t">
  <compiler angle="radian"/>
  <worldbody>
    <camera name="agentview" pos="0.658613 0 1.61035" quat="0.638018 0.30485 0.30485 0.638018"/>
    <body name="robot0_base" pos="-0.66 0 0.912">
      <body name="link1" pos="0 0 0.3">
        <joint name="j1" axis="0 0 1"/>
        <body name="robot0_right_hand" pos="0 0 0.1065" quat="0.923785 0 0 -0.382911">
          <camera name="robot0_eye_in_hand" pos="0.05 0 0" quat="0 0.707107 0.707107 0" fovy="75"/>
          <body name="gripper0_right_gripper" quat="0.707107 0 0 -0.707107">
            <body name="gripper0_eef" pos="0 0 0.097">
              <site name="gripper0_grip_site" pos="0 0 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"#;

    #[test]
    fn static_camera_and_base() {
        let m = Mjcf::parse(MODEL).expect("parses");
        let base = m.static_body_pose("robot0_base").expect("static");
        assert!((base.translation.vector - Vector3::new(-0.66, 0.0, 0.912)).norm() < 1e-12);
        let cam = m.camera("agentview", "robot0_right_hand").expect("camera");
        assert_eq!(cam.fovy_deg, 45.0);
        let CameraMount::Fixed { world_from_cam } = cam.mount else {
            panic!("agentview must be fixed")
        };
        // robosuite's extrinsic for this camera (OpenCV axes) is [[0, .628, -.778], [1, 0, 0],
        // [0, -.778, -.628]]: MuJoCo axes are that with y and z flipped.
        let r = world_from_cam.rotation.to_rotation_matrix();
        let want = Matrix3::new(
            0.0, -0.628266, 0.777998, 1.0, 0.0, 0.0, 0.0, 0.777998, 0.628266,
        );
        assert!((r.matrix() - want).abs().max() < 1e-5, "{r:?}");
    }

    #[test]
    fn wrist_camera_and_grip_site_are_mounted_on_hand() {
        let m = Mjcf::parse(MODEL).expect("parses");
        let cam = m
            .camera("robot0_eye_in_hand", "robot0_right_hand")
            .expect("camera");
        assert_eq!(cam.fovy_deg, 75.0);
        let CameraMount::OnBody { body_from_cam, .. } = cam.mount else {
            panic!("wrist camera must be on the hand")
        };
        assert!((body_from_cam.translation.vector - Vector3::new(0.05, 0.0, 0.0)).norm() < 1e-12);
        // The grip site sits 0.097 m along the hand's z axis (the gripper body only rotates about z).
        let site = m
            .site_in_body("gripper0_grip_site", "robot0_right_hand")
            .expect("rigid");
        assert!((site.translation.vector - Vector3::new(0.0, 0.0, 0.097)).norm() < 1e-12);
        // The hand itself is behind a joint: not static.
        let err = m.static_body_pose("robot0_right_hand").unwrap_err();
        assert!(matches!(err, MjcfError::NotRigid { ref moving, .. } if moving == "link1"));
    }

    #[test]
    fn orientation_forms_agree() {
        // 90° about z written five ways, in degrees (MuJoCo's default unit).
        let forms = [
            r#"quat="0.7071068 0 0 0.7071068""#,
            r#"axisangle="0 0 1 90""#,
            r#"euler="0 0 90""#,
            r#"xyaxes="0 1 0 -1 0 0""#,
        ];
        for f in forms {
            let xml = format!(
                r#"<mujoco><worldbody><body name="b" pos="1 2 3" {f}/></worldbody></mujoco>"#
            );
            let m = Mjcf::parse(&xml).expect("parses");
            let p = m.static_body_pose("b").expect("static");
            let x = p.rotation * Vector3::x();
            assert!((x - Vector3::y()).norm() < 1e-6, "{f}: {x:?}");
        }
        let xml = r#"<mujoco><worldbody><body name="b" zaxis="1 0 0"/></worldbody></mujoco>"#;
        let p = Mjcf::parse(xml)
            .expect("parses")
            .static_body_pose("b")
            .expect("static");
        assert!((p.rotation * Vector3::z() - Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn extrinsic_euler_differs_from_intrinsic() {
        let intr = r#"<mujoco><compiler eulerseq="xyz"/><worldbody><body name="b" euler="90 90 0"/></worldbody></mujoco>"#;
        let extr = r#"<mujoco><compiler eulerseq="XYZ"/><worldbody><body name="b" euler="90 90 0"/></worldbody></mujoco>"#;
        let a = Mjcf::parse(intr)
            .expect("ok")
            .static_body_pose("b")
            .expect("ok");
        let b = Mjcf::parse(extr)
            .expect("ok")
            .static_body_pose("b")
            .expect("ok");
        // Intrinsic x then y: R = Rx·Ry; extrinsic: R = Ry·Rx.
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
        let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
        let ra = a.rotation.to_rotation_matrix();
        let rb = b.rotation.to_rotation_matrix();
        assert!((ra.matrix() - (rx * ry).matrix()).abs().max() < 1e-9);
        assert!((rb.matrix() - (ry * rx).matrix()).abs().max() < 1e-9);
    }

    #[test]
    fn errors_name_the_problem() {
        let e = Mjcf::parse(MODEL)
            .expect("parses")
            .camera("frontview", "robot0_right_hand")
            .unwrap_err()
            .to_string();
        assert!(e.contains("frontview") && e.contains("agentview"), "{e}");
        let e =
            Mjcf::parse(r#"<mujoco><worldbody><camera name="c" pos="0 0"/></worldbody></mujoco>"#)
                .unwrap_err()
                .to_string();
        assert!(
            e.contains("line 1") && e.contains("pos") && e.contains("3 numbers"),
            "{e}"
        );
        let e = Mjcf::parse(
            r#"<mujoco><worldbody><camera name="c" mode="targetbody"/></worldbody></mujoco>"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("targetbody"), "{e}");
        assert!(matches!(
            Mjcf::parse("<mujoco><worldbody>").unwrap_err(),
            MjcfError::Xml(_)
        ));
        assert!(matches!(
            Mjcf::parse("<mujoco/>").unwrap_err(),
            MjcfError::NoWorldbody
        ));
    }
}
