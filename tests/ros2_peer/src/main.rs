//! torquewatch's ROS 2 test peer: an independent ROS 2 implementation (Atostek's ros2-client on RustDDS) with
//! its own definitions of the message types. It plays a joint-state recording on `/joint_states` at the
//! recording's own timing (the robot), listens to `/torquewatch/collision`, `/torquewatch/level`,
//! `/torquewatch/contact`, `/diagnostics` and the controller's `/<controller>/joint_trajectory` (what the node
//! answers), and prints a JSON summary on stdout.
//!
//! Usage: torquewatch-ros2-peer --input FILE.csv [--controller NAME] [--linger S] [--wait-s S]
//!   FILE.csv: a first line `t,<joint names…>` naming the joints, then rows t (s), q (rad) × n, qd (rad/s) × n,
//!   tau (N·m) × n.

use std::collections::BTreeMap;
use std::time::{Duration as StdDuration, Instant, SystemTime, UNIX_EPOCH};

use ros2_client::{
    Context, MessageTypeName, Name, NodeEvent, NodeName, NodeOptions, QosProfile,
    qos::{Durability, History, WhenFull},
};
use serde::{Deserialize, Serialize};

// -- the message types, written from the ROS 2 .msg files (independent of torquewatch's Python definitions) --------
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct Time {
    sec: i32,
    nanosec: u32,
}
impl Time {
    fn from_secs(s: f64) -> Time {
        let sec = s.floor();
        Time { sec: sec as i32, nanosec: (((s - sec) * 1e9).round() as u32).min(999_999_999) }
    }
    fn secs(&self) -> f64 {
        self.sec as f64 + 1e-9 * self.nanosec as f64
    }
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct Duration {
    sec: i32,
    nanosec: u32,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct Header {
    stamp: Time,
    frame_id: String,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct JointState {
    header: Header,
    name: Vec<String>,
    position: Vec<f64>,
    velocity: Vec<f64>,
    effort: Vec<f64>,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct Bool {
    data: bool,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct UInt8 {
    data: u8,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct Wrench {
    force: Vector3,
    torque: Vector3,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct WrenchStamped {
    header: Header,
    wrench: Wrench,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct JointTrajectoryPoint {
    positions: Vec<f64>,
    velocities: Vec<f64>,
    accelerations: Vec<f64>,
    effort: Vec<f64>,
    time_from_start: Duration,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct JointTrajectory {
    header: Header,
    joint_names: Vec<String>,
    points: Vec<JointTrajectoryPoint>,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct KeyValue {
    key: String,
    value: String,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct DiagnosticStatus {
    level: u8,
    name: String,
    message: String,
    hardware_id: String,
    values: Vec<KeyValue>,
}
#[derive(Serialize, Deserialize, Clone, Debug, Default)]
struct DiagnosticArray {
    header: Header,
    status: Vec<DiagnosticStatus>,
}
impl ros2_client::Message for JointState {}
impl ros2_client::Message for Bool {}
impl ros2_client::Message for UInt8 {}
impl ros2_client::Message for WrenchStamped {}
impl ros2_client::Message for JointTrajectory {}
impl ros2_client::Message for DiagnosticArray {}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_secs_f64()
}

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

fn read_input(path: &str) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("input: cannot read {path}: {e}"));
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().expect("input: empty").split(',').map(|s| s.trim().to_string()).collect();
    assert_eq!(header[0], "t", "input: the first column must be t");
    let names: Vec<String> = header[1..].to_vec();
    let rows: Vec<Vec<f64>> = lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split(',').map(|v| v.trim().parse::<f64>().expect("input: not a number")).collect())
        .collect();
    for row in &rows {
        assert_eq!(row.len(), 1 + 3 * names.len(), "input: a row needs t, q, qd and tau for every joint");
    }
    (names, rows)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let input = arg(&args, "--input").expect("--input FILE.csv");
    let controller = arg(&args, "--controller").unwrap_or_else(|| "joint_trajectory_controller".to_string());
    let linger: f64 = arg(&args, "--linger").map(|v| v.parse().unwrap()).unwrap_or(1.0);
    let wait_s: f64 = arg(&args, "--wait-s").map(|v| v.parse().unwrap()).unwrap_or(15.0);
    let (names, rows) = read_input(&input);
    let n = names.len();

    // the domain as ROS 2 takes it: ROS_DOMAIN_ID, else 0
    let domain: u16 = std::env::var("ROS_DOMAIN_ID").ok().filter(|v| !v.trim().is_empty())
        .map(|v| v.trim().parse().expect("ROS_DOMAIN_ID: not a number")).unwrap_or(0);
    let context = Context::with_options(ros2_client::context::ContextOptions::new().domain_id(domain)).expect("DDS context");
    let mut node = context
        .new_node(NodeName::new("/torquewatch_test", "ros2_client_peer").unwrap(), NodeOptions::new().enable_rosout(false))
        .expect("node");
    let spinner = node.spinner().expect("spinner");
    std::thread::spawn(move || futures::executor::block_on(spinner.spin()));
    let events = node.status_receiver(); // (after the spinner: it delivers them)

    let reliable = QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 });
    let listen = QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 1000 });
    let topic = |node: &mut ros2_client::Node, name: &str, pkg: &str, ty: &str| {
        node.create_topic(&Name::new("/", name.trim_start_matches('/')).unwrap(), MessageTypeName::new(pkg, ty), &reliable)
            .expect("topic")
    };
    let t_js = topic(&mut node, "/joint_states", "sensor_msgs", "JointState");
    let t_collision = node.create_topic(&Name::new("/torquewatch", "collision").unwrap(), MessageTypeName::new("std_msgs", "Bool"), &reliable).unwrap();
    let t_level = node.create_topic(&Name::new("/torquewatch", "level").unwrap(), MessageTypeName::new("std_msgs", "UInt8"), &reliable).unwrap();
    let t_contact = node.create_topic(&Name::new("/torquewatch", "contact").unwrap(), MessageTypeName::new("geometry_msgs", "WrenchStamped"), &reliable).unwrap();
    let t_diag = topic(&mut node, "/diagnostics", "diagnostic_msgs", "DiagnosticArray");
    let t_traj = node
        .create_topic(&Name::new(&format!("/{controller}"), "joint_trajectory").unwrap(), MessageTypeName::new("trajectory_msgs", "JointTrajectory"), &reliable)
        .unwrap();
    let joint_states = node.create_publisher::<JointState>(&t_js, None).expect("publisher");
    let collision = node.create_subscription::<Bool>(&t_collision, Some(listen.clone())).unwrap();
    let level = node.create_subscription::<UInt8>(&t_level, Some(listen.clone())).unwrap();
    let contact = node.create_subscription::<WrenchStamped>(&t_contact, Some(listen.clone())).unwrap();
    let diagnostics = node.create_subscription::<DiagnosticArray>(&t_diag, Some(listen.clone())).unwrap();
    let trajectory = node.create_subscription::<JointTrajectory>(&t_traj, Some(listen.clone())).unwrap();

    // wait for the node: its reader of /joint_states and its graph entry
    let mut nodes_seen: std::collections::BTreeSet<String> = std::collections::BTreeSet::new();
    let waited = Instant::now();
    while waited.elapsed().as_secs_f64() < wait_s {
        if let Some(rx) = &events {
            while let Ok(event) = rx.try_recv() {
                if let NodeEvent::ParticipantEntities(info) = event {
                    for entity in info.nodes() {
                        nodes_seen.insert(entity.fully_qualified_name());
                    }
                }
            }
        }
        if node.subscription_count("/joint_states") > 0 && node.publisher_count("/torquewatch/collision") > 0 {
            break;
        }
        std::thread::sleep(StdDuration::from_millis(20));
    }
    std::thread::sleep(StdDuration::from_millis(500)); // the matched endpoints settle

    let mut summary = serde_json::Map::new();
    let mut levels: BTreeMap<u8, u64> = BTreeMap::new();
    let (mut collision_true, mut collision_false) = (0u64, 0u64);
    let mut first_collision: Option<(f64, usize)> = None;
    let mut contacts = Vec::new();
    let mut trajectories = Vec::new();
    let mut diagnostic_messages: Vec<String> = Vec::new();
    let t0 = rows.first().map(|r| r[0]).unwrap_or(0.0);
    let epoch = now() + 0.05;
    let start = Instant::now() + StdDuration::from_millis(50);
    let mut sent = 0usize;
    let mut late = 0usize;
    let end_at = rows.last().map(|r| r[0] - t0).unwrap_or(0.0) + linger;
    loop {
        let since = Instant::now().saturating_duration_since(start).as_secs_f64();
        // publish every row that is due, stamped at its nominal time
        while sent < rows.len() && rows[sent][0] - t0 <= since {
            let row = &rows[sent];
            if since - (row[0] - t0) > 0.002 {
                late += 1;
            }
            let message = JointState {
                header: Header { stamp: Time::from_secs(epoch + row[0] - t0), frame_id: String::new() },
                name: names.clone(),
                position: row[1..1 + n].to_vec(),
                velocity: row[1 + n..1 + 2 * n].to_vec(),
                effort: row[1 + 2 * n..1 + 3 * n].to_vec(),
            };
            joint_states.publish(message).expect("publish");
            sent += 1;
        }
        while let Ok(Some((m, _))) = collision.take() {
            if m.data {
                collision_true += 1;
                if first_collision.is_none() {
                    first_collision = Some((now(), sent));
                }
            } else {
                collision_false += 1;
            }
        }
        while let Ok(Some((m, _))) = level.take() {
            *levels.entry(m.data).or_insert(0) += 1;
        }
        while let Ok(Some((m, _))) = contact.take() {
            contacts.push(serde_json::json!({"frame_id": m.header.frame_id, "stamp": m.header.stamp.secs(),
                "force": [m.wrench.force.x, m.wrench.force.y, m.wrench.force.z]}));
        }
        while let Ok(Some((m, _))) = trajectory.take() {
            let points: Vec<serde_json::Value> = m.points.iter().map(|p| serde_json::json!({"positions": p.positions,
                "time_from_start": p.time_from_start.sec as f64 + 1e-9 * p.time_from_start.nanosec as f64})).collect();
            trajectories.push(serde_json::json!({"received": now(), "after_sample": sent, "joint_names": m.joint_names,
                "stamp": m.header.stamp.secs(), "points": points}));
        }
        while let Ok(Some((m, _))) = diagnostics.take() {
            for status in m.status {
                diagnostic_messages.push(format!("{}: {}", status.level, status.message));
            }
        }
        if let Some(rx) = &events {
            while let Ok(event) = rx.try_recv() {
                if let NodeEvent::ParticipantEntities(info) = event {
                    for entity in info.nodes() {
                        nodes_seen.insert(entity.fully_qualified_name());
                    }
                }
            }
        }
        if sent >= rows.len() && since >= end_at {
            break;
        }
        std::thread::sleep(StdDuration::from_micros(200));
    }
    summary.insert("sent".into(), serde_json::json!(sent));
    summary.insert("late".into(), serde_json::json!(late));
    summary.insert("epoch".into(), serde_json::json!(epoch));
    summary.insert("t0".into(), serde_json::json!(t0));
    summary.insert("collision_true".into(), serde_json::json!(collision_true));
    summary.insert("collision_false".into(), serde_json::json!(collision_false));
    summary.insert("first_collision".into(), match first_collision {
        Some((wall, after)) => serde_json::json!({"received": wall, "after_sample": after}),
        None => serde_json::Value::Null,
    });
    summary.insert("levels".into(), serde_json::json!(levels.iter().map(|(k, v)| (k.to_string(), *v)).collect::<BTreeMap<String, u64>>()));
    summary.insert("contacts".into(), serde_json::json!(contacts));
    summary.insert("trajectories".into(), serde_json::json!(trajectories));
    summary.insert("diagnostics".into(), serde_json::json!(diagnostic_messages));
    summary.insert("nodes_seen".into(), serde_json::json!(nodes_seen));
    println!("{}", serde_json::Value::Object(summary));
    node.stop_spinner();
}
