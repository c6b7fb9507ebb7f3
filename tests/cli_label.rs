//! `fram-label` end to end on the real-simulator fixture and on corrupted copies of it.
use std::path::Path;
use std::process::Command;

use fram::data::LabelReader;

mod common;
use common::{fixture, run};

fn bin() -> Command {
    common::bin("fram-label")
}

fn files_in(dir: &Path) -> Vec<String> {
    common::files_in(dir)
}

#[test]
fn labels_the_fixture_with_previews_and_inspect() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("labels");
    let before = std::fs::read(fixture()).expect("fixture");
    let (ok, text) = run(bin()
        .arg("libero")
        .arg(fixture())
        .arg("--out")
        .arg(&out)
        .args(["--preview", "2", "--jobs", "2"]));
    assert!(ok, "{text}");
    assert!(text.contains("3 demos, 460 frames"), "{text}");
    // Input untouched; exactly one output; no temp files left.
    assert_eq!(std::fs::read(fixture()).expect("fixture"), before);
    assert_eq!(
        files_in(&out),
        vec!["libero_spatial_task0_demo.labels.hdf5", "previews"]
    );
    let previews = files_in(&out.join("previews/libero_spatial_task0_demo"));
    assert_eq!(previews.len(), 2, "{previews:?}");

    let label = out.join("libero_spatial_task0_demo.labels.hdf5");
    let r = LabelReader::open(&label).expect("label file reads");
    let h = r.header();
    assert_eq!((h.k, h.h), (16, 16));
    assert_eq!(h.views, vec!["agentview", "eye_in_hand"]);
    assert_eq!(h.image_convention, "upright");
    assert_eq!(h.source, "libero_spatial_task0_demo.hdf5");
    assert_eq!(h.source_bytes, before.len() as u64);
    assert_eq!(r.demo_names(), vec!["demo_0", "demo_1", "demo_2"]);
    let d = r.read_demo("demo_2").expect("demo");
    assert_eq!(d.frames, 158);
    assert_eq!(d.views[0].points.len(), 158 * 16 * 9);
    assert_eq!(d.views[1].valid.len(), 158 * 16);
    assert_eq!(d.state.len(), 158 * 10);
    assert!(d
        .views
        .iter()
        .all(|v| v.points.iter().all(|x| x.is_finite())));
    // Agentview sees the whole scripted motion.
    assert!(d.views[0].valid.iter().all(|m| *m == 1));

    let (ok, text) = run(bin().arg("inspect").arg(&label));
    assert!(ok && text.contains("3 demos, 460 frames"), "{text}");
    let png = tmp.path().join("inspect.png");
    let (ok, text) = run(bin()
        .arg("inspect")
        .arg(&label)
        .args(["--demo", "1", "--frame", "40", "--out"])
        .arg(&png));
    assert!(ok, "{text}");
    let img = image::open(&png).expect("png").to_rgb8();
    assert!(img.width() > 2 * 128 && img.height() > 128);
    let (ok, text) = run(bin()
        .arg("inspect")
        .arg(&label)
        .args(["--demo", "1", "--frame", "999", "--out"])
        .arg(&png));
    assert!(!ok && text.contains("152 frames"), "{text}");
}

#[test]
fn the_temporary_of_a_killed_run_is_removed_and_reported() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("labels");
    std::fs::create_dir_all(&out).expect("out dir");
    // What `kill -9` during an earlier run leaves: the output's temporary, named with the pid
    // of a process that no longer exists (above the kernel's pid_max), and one of a live
    // process (pid 1), which must be left alone.
    let name = "libero_spatial_task0_demo.labels.hdf5";
    let stale = out.join(format!("{name}.tmp-4194321"));
    let live = out.join(format!("{name}.tmp-1"));
    for p in [&stale, &live] {
        std::fs::write(p, vec![0u8; 4096]).expect("temporary");
    }
    let (ok, text) = run(bin()
        .arg("libero")
        .arg(fixture())
        .arg("--out")
        .arg(&out)
        .args(["--preview", "0"]));
    assert!(ok, "{text}");
    assert!(!stale.exists(), "{text}");
    assert!(live.exists());
    assert!(
        text.contains(&format!(
            "removed {}, left by a killed run",
            stale.display()
        )),
        "{text}"
    );
    assert!(out.join(name).exists());
}

#[test]
fn a_truncated_file_fails_alone_and_leaves_no_output() {
    let tmp = tempfile::tempdir().expect("tmp");
    let inputs = tmp.path().join("in");
    std::fs::create_dir_all(&inputs).expect("mkdir");
    let bytes = std::fs::read(fixture()).expect("fixture");
    std::fs::write(inputs.join("broken.hdf5"), &bytes[..bytes.len() / 2]).expect("write");
    std::fs::copy(fixture(), inputs.join("good.hdf5")).expect("copy");
    let out = tmp.path().join("out");
    let (ok, text) = run(bin().arg("libero").arg(&inputs).arg("--out").arg(&out));
    assert!(!ok, "a failed file must fail the run: {text}");
    assert!(text.contains("broken.hdf5"), "{text}");
    assert!(text.contains("1 file(s) failed"), "{text}");
    assert_eq!(files_in(&out), vec!["good.labels.hdf5"]);
}

#[test]
fn a_missing_dataset_is_named_and_nothing_is_written() {
    let tmp = tempfile::tempdir().expect("tmp");
    let bad = tmp.path().join("missing.hdf5");
    std::fs::copy(fixture(), &bad).expect("copy");
    {
        let f = hdf5::File::open_rw(&bad).expect("open copy");
        f.group("data/demo_1/obs")
            .expect("obs")
            .unlink("ee_ori")
            .expect("unlink");
    }
    let out = tmp.path().join("out");
    let (ok, text) = run(bin().arg("libero").arg(&bad).arg("--out").arg(&out));
    assert!(!ok, "{text}");
    assert!(
        text.contains("missing.hdf5") && text.contains("demo_1") && text.contains("ee_ori"),
        "{text}"
    );
    assert!(files_in(&out).is_empty(), "{:?}", files_in(&out));
}

#[test]
fn a_wrong_shape_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let bad = tmp.path().join("shape.hdf5");
    std::fs::copy(fixture(), &bad).expect("copy");
    {
        let f = hdf5::File::open_rw(&bad).expect("open copy");
        let obs = f.group("data/demo_0/obs").expect("obs");
        obs.unlink("ee_pos").expect("unlink");
        obs.new_dataset::<f64>()
            .shape([150, 2])
            .create("ee_pos")
            .expect("create");
    }
    let out = tmp.path().join("out");
    let (ok, text) = run(bin().arg("libero").arg(&bad).arg("--out").arg(&out));
    assert!(!ok, "{text}");
    assert!(text.contains("demo_0") && text.contains("ee_pos"), "{text}");
    assert!(files_in(&out).is_empty());
}

#[test]
fn usage_errors_are_reported() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (ok, text) = run(bin()
        .arg("libero")
        .arg(tmp.path())
        .arg("--out")
        .arg(tmp.path().join("o")));
    assert!(!ok && text.contains("no LIBERO .hdf5 files"), "{text}");
    let (ok, text) = run(bin()
        .arg("libero")
        .arg(fixture())
        .args(["--k", "1", "--out"])
        .arg(tmp.path()));
    assert!(!ok && text.contains("--k"), "{text}");
    let (ok, text) = run(bin().arg("libero").arg("--help"));
    assert!(
        ok && text.contains("--preview") && text.contains("--horizon"),
        "{text}"
    );
}

/// Replace `data/<demo>.attrs["model_file"]` in a copy of the fixture.
fn with_model_file(path: &Path, demo: &str, edit: impl Fn(&str) -> String) {
    use hdf5::types::VarLenUnicode;
    let f = hdf5::File::open_rw(path).expect("open copy");
    let g = f.group(&format!("data/{demo}")).expect("demo group");
    let xml: VarLenUnicode = g
        .attr("model_file")
        .expect("model_file")
        .read_scalar()
        .expect("string");
    let new: VarLenUnicode = edit(xml.as_str()).parse().expect("utf-8");
    g.delete_attr("model_file").expect("delete");
    g.new_attr::<VarLenUnicode>()
        .create("model_file")
        .expect("create")
        .write_scalar(&new)
        .expect("write");
}

#[test]
fn a_missing_camera_and_a_broken_mjcf_are_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let nocam = tmp.path().join("nocam.hdf5");
    std::fs::copy(fixture(), &nocam).expect("copy");
    with_model_file(&nocam, "demo_2", |x| {
        x.replace("name=\"agentview\"", "name=\"agentview_moved\"")
    });
    let broken = tmp.path().join("brokenxml.hdf5");
    std::fs::copy(fixture(), &broken).expect("copy");
    with_model_file(&broken, "demo_1", |x| x[..x.len() / 2].to_owned());
    let out = tmp.path().join("out");
    let (ok, text) = run(bin()
        .arg("libero")
        .arg(&nocam)
        .arg(&broken)
        .arg("--out")
        .arg(&out));
    assert!(!ok, "{text}");
    let cam_line = text
        .lines()
        .find(|l| l.contains("nocam.hdf5") && l.contains("FAIL"))
        .unwrap_or_else(|| panic!("no failure line for nocam.hdf5: {text}"));
    assert!(
        cam_line.contains("demo_2")
            && cam_line.contains("model_file")
            && cam_line.contains("agentview"),
        "{cam_line}"
    );
    let xml_line = text
        .lines()
        .find(|l| l.contains("brokenxml.hdf5") && l.contains("FAIL"))
        .unwrap_or_else(|| panic!("no failure line for brokenxml.hdf5: {text}"));
    assert!(
        xml_line.contains("demo_1") && xml_line.contains("XML"),
        "{xml_line}"
    );
    assert!(files_in(&out).is_empty(), "{:?}", files_in(&out));
}
