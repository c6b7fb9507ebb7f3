//! `fram-eval collect` end to end in the real LIBERO simulator (the venv of
//! `scripts/setup-sim.sh`): one scripted-expert demo of LIBERO-Spatial task 0 at 64 px, read back
//! with fram's LIBERO reader and labelled; the re-run skips the finished task, and asking for more
//! demos resumes it; a LIBERO-Object flat box goes into the basket; a task the expert keeps failing
//! is given up after 10 attempts; a task whose goal is not On/In fails naming the goal.
use std::path::Path;
use std::process::{Command, Output};

use fram::data::DemoRecord;
use fram::data::{LiberoFile, ObsAlignment, OBS_ALIGNMENT_ATTR};

mod common;

const TASK0: &str =
    "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate";

fn eval_bin() -> Command {
    common::bin("fram-eval")
}

fn collect_cmd(out: &Path, suite: &str, task: usize) -> Command {
    collect_n(out, suite, task, 1, 2)
}

/// `episodes` demos in at most `attempts` attempts of at most 250 steps.
fn collect_n(out: &Path, suite: &str, task: usize, episodes: usize, attempts: usize) -> Command {
    collect_steps(out, suite, task, episodes, attempts, 250)
}

fn collect_steps(
    out: &Path,
    suite: &str,
    task: usize,
    episodes: usize,
    attempts: usize,
    max_steps: usize,
) -> Command {
    let mut c = eval_bin();
    c.args(["collect", "--suite", suite, "--tasks"])
        .arg(task.to_string())
        .arg("--episodes")
        .arg(episodes.to_string())
        .arg("--max-attempts")
        .arg(attempts.to_string())
        .args(["--render", "64"])
        .arg("--max-steps")
        .arg(max_steps.to_string())
        .arg("--out")
        .arg(out);
    c
}

/// The `seed` attribute `collect` gives each demo.
fn demo_seed(file: &Path, demo: &str) -> i64 {
    hdf5::File::open(file)
        .and_then(|h5| h5.group(&format!("data/{demo}")))
        .and_then(|g| g.attr("seed"))
        .and_then(|a| a.read_scalar())
        .expect("demo seed")
}

fn run_ok(c: &mut Command) -> Output {
    common::run_ok(c)
}

#[test]
fn the_expert_demo_is_a_libero_file_that_labels_and_is_kept_on_rerun() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("demos");
    run_ok(&mut collect_cmd(&out, "libero_spatial", 0));
    let file = out.join(format!("{TASK0}_demo.hdf5"));
    let f = LiberoFile::open(&file).expect("the task's demo file");
    assert_eq!(f.demo_names(), ["demo_0"]);
    for view in ["agentview", "eye_in_hand"] {
        assert_eq!(
            f.image_size("demo_0", view).expect("size"),
            (64, 64),
            "{view}"
        );
    }
    let p = f.read_poses("demo_0").expect("poses");
    assert!(
        p.frames() > 20 && p.frames() <= 250,
        "{} frames",
        p.frames()
    );
    for a in &p.actions {
        assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)), "{a:?}");
    }
    // The gripper closed on the object at some point.
    assert!(p.actions.iter().any(|a| a[6] > 0.5));
    assert_eq!(
        f.data_str_attr(OBS_ALIGNMENT_ATTR).expect("alignment attr"),
        "before_action"
    );
    assert_eq!(
        f.obs_alignment("demo_0").expect("alignment"),
        ObsAlignment::BeforeAction
    );
    assert_eq!(f.image_convention().expect("convention"), "opengl");
    assert!(f
        .bddl_file_name()
        .expect("bddl")
        .ends_with(&format!("{TASK0}.bddl")));
    let (states, sdim) = f.read_states("demo_0").expect("states");
    assert_eq!(states.len(), sdim * p.frames());
    let seed = demo_seed(&file, "demo_0");
    assert!((0..2).contains(&seed), "{seed}");
    // Nothing but the finished file (and the worker logs) is left.
    let names: Vec<String> = std::fs::read_dir(&out)
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    // It labels like any LIBERO file.
    let labels = tmp.path().join("labels");
    fram::label::label_file(&file, &labels, &Default::default(), &|| {}).expect("labels");

    // The same command again keeps the finished file.
    let before = std::fs::metadata(&file)
        .and_then(|m| m.modified())
        .expect("mtime");
    let again = run_ok(&mut collect_cmd(&out, "libero_spatial", 0));
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(err.contains("skipped"), "{err}");
    let after = std::fs::metadata(&file)
        .and_then(|m| m.modified())
        .expect("mtime");
    assert_eq!(before, after);

    // Asking for more demos resumes: the first demo is kept as it was, the attempts go on
    // after its seed, and no partial file is left.
    let first = DemoRecord::read(&LiberoFile::open(&file).expect("open"), "demo_0").expect("demo");
    let more = run_ok(&mut collect_n(&out, "libero_spatial", 0, 2, 4));
    let err = String::from_utf8_lossy(&more.stderr);
    assert!(err.contains("resuming with its 1 demos"), "{err}");
    let f = LiberoFile::open(&file).expect("the extended file");
    assert_eq!(f.demo_names(), ["demo_0", "demo_1"]);
    assert_eq!(DemoRecord::read(&f, "demo_0").expect("demo_0"), first);
    let seed1 = demo_seed(&file, "demo_1");
    assert!(seed1 > seed && seed1 < 4, "seeds {seed}, {seed1}");
    assert!(!fram::sim::partial_file(&file).exists());
}

#[test]
fn the_expert_puts_a_flat_box_beside_tall_neighbours_into_the_basket() {
    // LIBERO-Object task 1: the cream cheese box (1.8 cm high) lies beside a tall tomato sauce
    // can the hand hits if it grasps at the box's centre, and the basket's walls are higher than
    // its contain region: the expert has to grasp off-centre and carry above the walls.
    let tmp = tempfile::tempdir().expect("tmp");
    let o = run_ok(&mut collect_n(tmp.path(), "libero_object", 1, 1, 2));
    let err = String::from_utf8_lossy(&o.stderr);
    let file = tmp
        .path()
        .join("pick_up_the_cream_cheese_and_place_it_in_the_basket_demo.hdf5");
    let f = LiberoFile::open(&file).unwrap_or_else(|e| panic!("{e}\n{err}"));
    assert_eq!(f.demo_names(), ["demo_0"]);
    let p = f.read_poses("demo_0").expect("poses");
    assert!(p.actions.iter().any(|a| a[6] > 0.5), "never closed");
}

#[test]
fn a_task_the_expert_keeps_failing_is_given_up_after_ten_attempts() {
    let tmp = tempfile::tempdir().expect("tmp");
    // 25 steps are far too few to reach the bowl: every attempt fails, quickly.
    let o = collect_steps(tmp.path(), "libero_spatial", 0, 5, 15, 25)
        .output()
        .expect("run fram-eval");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("failed its first 10 attempts"), "{err}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains(" 0/10 "), "{stdout}");
    assert!(!tmp.path().join(format!("{TASK0}_demo.hdf5")).exists());
}

#[test]
fn a_task_the_expert_cannot_do_fails_naming_its_goal() {
    let tmp = tempfile::tempdir().expect("tmp");
    // LIBERO-Goal task 0: "open the middle drawer of the cabinet", goal (Open ...).
    let o = collect_cmd(tmp.path(), "libero_goal", 0)
        .output()
        .expect("run");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("open_the_middle_drawer_of_the_cabinet")
            && err.to_lowercase().contains("(open wooden_cabinet_1"),
        "{err}"
    );
    assert!(!tmp
        .path()
        .join("open_the_middle_drawer_of_the_cabinet_demo.hdf5")
        .exists());
}
