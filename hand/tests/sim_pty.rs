//! The simulated hand over a real pseudo-terminal, driven through
//! `SerialLink` (the `serialport` crate), as a real client would.

use std::time::{Duration, Instant};

use autograsp_hand::protocol::{Command, ReplyData, ReplyVariant};
use autograsp_hand::sim::{Faults, SimConfig, SimHand, VirtualObject};
use autograsp_hand::transport::{HandLink, LinkState, SerialConfig, SerialLink};

const WAIT: Duration = Duration::from_millis(500);

fn open(sim: &SimHand) -> SerialLink {
    let path = sim.path().to_string_lossy().into_owned();
    SerialLink::open(SerialConfig::new(path)).expect("open pty slave")
}

/// Sends `cmd` and waits for its reply.
fn ask(link: &mut SerialLink, cmd: &Command) -> Option<autograsp_hand::protocol::Reply> {
    link.send(cmd).expect("send");
    link.recv(WAIT).expect("recv")
}

/// Commands `targets` at ~50 Hz for `dur`, returning the last reply.
fn drive(
    link: &mut SerialLink,
    targets: [f32; 6],
    variant: ReplyVariant,
    dur: Duration,
) -> autograsp_hand::protocol::Reply {
    let cmd = Command::position_deg(&targets, variant);
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < dur || last.is_none() {
        if let Some(r) = ask(link, &cmd) {
            last = Some(r);
        }
        std::thread::sleep(Duration::from_millis(20));
        assert!(t0.elapsed() < dur + Duration::from_secs(5), "no replies");
    }
    last.expect("a reply")
}

#[test]
fn replies_of_every_variant() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let mut link = open(&sim);
    for variant in ReplyVariant::ALL {
        let r = ask(&mut link, &Command::position_deg(&[10.0; 6], variant)).expect("reply");
        assert_eq!(r.variant(), variant);
        assert_eq!(r.header & 0x0F, variant.nibble());
        assert_eq!(r.header & 0xF0, 0x10, "header echoes the command");
        match r.data {
            ReplyData::V1 { touch, .. } | ReplyData::V2 { touch, .. } => {
                assert_eq!(touch, [0; 30], "no object, no touch")
            }
            ReplyData::V3 { .. } => {}
        }
        let ro = ask(&mut link, &Command::ReadOnly { variant }).expect("read-only reply");
        assert_eq!(ro.variant(), variant);
        assert_eq!(ro.header, 0xA0 | variant.nibble());
    }
    // Misc frames get no reply but are acted on.
    link.send(&Command::UpsamplingOn).unwrap();
    link.send(&Command::Grip { grip: 2, speed: 9 }).unwrap();
    assert!(link.recv(Duration::from_millis(100)).unwrap().is_none());
    let snap = sim.snapshot();
    assert!(snap.upsampling);
    assert_eq!(snap.last_grip, Some((2, 9)));
    assert_eq!(snap.read_only_frames, 3);
    assert_eq!(snap.control_frames, 3);
    assert_eq!(link.state(Instant::now()), LinkState::Up);
    let done = sim.shutdown().unwrap();
    assert_eq!(done.replies_sent, 6);
}

#[test]
fn joints_move_toward_targets_within_speed_limit() {
    let cfg = SimConfig {
        max_speed_deg_s: 200.0,
        ..SimConfig::default()
    };
    let sim = SimHand::spawn(cfg).unwrap();
    let mut link = open(&sim);
    let targets = [60.0, 50.0, 40.0, 30.0, 20.0, -45.0];
    let t0 = Instant::now();
    let early = ask(
        &mut link,
        &Command::position_deg(&targets, ReplyVariant::V2),
    )
    .unwrap();
    // Right after the first command almost nothing has moved.
    assert!(early.positions_deg()[0] < 200.0 * t0.elapsed().as_secs_f32() + 1.0);
    std::thread::sleep(Duration::from_millis(100));
    let mid = ask(
        &mut link,
        &Command::position_deg(&targets, ReplyVariant::V2),
    )
    .unwrap();
    let speed_bound = 200.0 * t0.elapsed().as_secs_f32() + 1.0;
    assert!(
        mid.positions_deg()[0] > 1.0,
        "moving: {:?}",
        mid.positions_deg()
    );
    assert!(
        mid.positions_deg()[0] <= speed_bound,
        "{:?}",
        mid.positions_deg()
    );
    let jv = mid.joint_velocities_rad_s().unwrap();
    assert!(jv.iter().take(5).any(|v| *v > 0.0) || mid.positions_deg()[4] >= 19.5);
    let last = drive(
        &mut link,
        targets,
        ReplyVariant::V2,
        Duration::from_millis(800),
    );
    for (p, t) in last.positions_deg().iter().zip(targets) {
        assert!((p - t).abs() < 1.0, "{p} vs {t}");
    }
    assert_eq!(last.status, 0);
}

#[test]
fn touch_rises_on_the_object_and_stall_bits_set() {
    let cfg = SimConfig {
        object: Some(VirtualObject { size_mm: 60.0 }),
        ..SimConfig::default()
    };
    let sim = SimHand::spawn(cfg).unwrap();
    let mut link = open(&sim);
    let open_reply = drive(
        &mut link,
        [40.0; 6].map(|v| v),
        ReplyVariant::V1,
        Duration::from_millis(400),
    );
    assert!(open_reply.touch_raw().unwrap().iter().all(|&t| t == 0));
    let light = drive(
        &mut link,
        [55.0, 55.0, 55.0, 55.0, 55.0, -20.0],
        ReplyVariant::V1,
        Duration::from_millis(400),
    );
    let hard = drive(
        &mut link,
        [90.0, 90.0, 90.0, 90.0, 90.0, -20.0],
        ReplyVariant::V1,
        Duration::from_millis(400),
    );
    let (fl, fh) = (
        light.touch_newtons().unwrap(),
        hard.touch_newtons().unwrap(),
    );
    for finger in 0..5 {
        let site = finger * 6;
        assert!(fl[site] > 0.0, "touch on contact");
        assert!(
            fh[site] > fl[site],
            "rises with squeeze: {} vs {}",
            fh[site],
            fl[site]
        );
        assert!(
            (hard.positions_deg()[finger] - 50.0).abs() < 0.5,
            "stopped at the object"
        );
        assert!(hard.joint_overridden(finger));
    }
    assert!(!hard.joint_overridden(5));
    // Releasing: touch back to zero.
    let released = drive(
        &mut link,
        [0.0; 6],
        ReplyVariant::V1,
        Duration::from_millis(500),
    );
    assert!(released.touch_raw().unwrap().iter().all(|&t| t == 0));
    assert_eq!(released.status, 0);
}

#[test]
fn leaves_api_control_after_300_ms() {
    let cfg = SimConfig {
        max_speed_deg_s: 50.0,
        ..SimConfig::default()
    };
    let sim = SimHand::spawn(cfg).unwrap();
    let mut link = open(&sim);
    ask(
        &mut link,
        &Command::position_deg(
            &[100.0; 5]
                .iter()
                .copied()
                .chain([-100.0])
                .collect::<Vec<_>>()
                .try_into()
                .unwrap(),
            ReplyVariant::V3,
        ),
    )
    .unwrap();
    assert!(sim.snapshot().api_active);
    std::thread::sleep(Duration::from_millis(200));
    assert!(sim.snapshot().api_active, "still in API after 200 ms");
    std::thread::sleep(Duration::from_millis(250));
    let snap = sim.snapshot();
    assert!(!snap.api_active, "left API after 450 ms of silence");
    assert_eq!(snap.api_timeouts, 1);
    let held = snap.positions_deg[0];
    assert!(held < 30.0);
    std::thread::sleep(Duration::from_millis(300));
    // Holds instead of going on toward 100°: a read-only frame shows it.
    let ro = ask(
        &mut link,
        &Command::ReadOnly {
            variant: ReplyVariant::V3,
        },
    )
    .unwrap();
    assert!(
        (ro.positions_deg()[0] - held).abs() < 0.5,
        "{} vs {held}",
        ro.positions_deg()[0]
    );
    assert!(
        !sim.snapshot().api_active,
        "read-only does not take control"
    );
    // A new control frame takes control again.
    ask(
        &mut link,
        &Command::position_deg(&[0.0; 6], ReplyVariant::V3),
    )
    .unwrap();
    let snap = sim.snapshot();
    assert!(snap.api_active);
    assert_eq!(snap.api_entries, 2);
}

#[test]
fn wrong_address_and_bad_checksum_get_no_reply() {
    use std::io::Write;
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    let path = sim.path().to_string_lossy().into_owned();
    let mut port = serialport::new(path, 460_800)
        .timeout(Duration::from_millis(200))
        .open()
        .unwrap();
    let cmd = Command::position_deg(&[5.0; 6], ReplyVariant::V3);
    port.write_all(&cmd.encode(0x51)).unwrap();
    let mut bad = cmd.encode(0x50);
    bad[5] ^= 0x01;
    port.write_all(&bad).unwrap();
    let mut buf = [0u8; 64];
    assert!(port.read(&mut buf).is_err(), "no reply expected");
    // Noise then a valid frame: answered.
    port.write_all(&[0x00, 0x13, 0x7E, 0x99]).unwrap();
    port.write_all(&cmd.encode(0x50)).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let n = port.read(&mut buf).unwrap();
    assert!(n > 0);
    let snap = sim.snapshot();
    assert_eq!(snap.wrong_address, 1);
    assert!(snap.bad_checksums >= 1);
    assert_eq!(snap.control_frames, 1);
}

#[test]
fn fault_dropped_replies() {
    let cfg = SimConfig {
        faults: Faults {
            drop_reply_prob: 0.5,
            ..Faults::default()
        },
        ..SimConfig::default()
    };
    let sim = SimHand::spawn(cfg).unwrap();
    let mut link = open(&sim);
    let cmd = Command::position_deg(&[1.0; 6], ReplyVariant::V3);
    let mut got = 0;
    for _ in 0..40 {
        link.send(&cmd).unwrap();
        if link.recv(Duration::from_millis(60)).unwrap().is_some() {
            got += 1;
        }
    }
    let snap = sim.snapshot();
    assert_eq!(snap.replies_dropped + snap.replies_sent, 40);
    assert!(
        snap.replies_dropped > 5 && snap.replies_sent > 5,
        "{snap:?}"
    );
    assert_eq!(got, snap.replies_sent);
    sim.set_faults(Faults {
        drop_reply_prob: 1.0,
        ..Faults::default()
    })
    .unwrap();
    link.send(&cmd).unwrap();
    assert!(link.recv(Duration::from_millis(100)).unwrap().is_none());
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(link.state(Instant::now()), LinkState::Silent);
}

#[test]
fn fault_corrupted_replies_and_garbage() {
    let cfg = SimConfig {
        faults: Faults {
            corrupt_reply_prob: 1.0,
            ..Faults::default()
        },
        ..SimConfig::default()
    };
    let sim = SimHand::spawn(cfg).unwrap();
    let mut link = open(&sim);
    let cmd = Command::position_deg(&[1.0; 6], ReplyVariant::V1);
    for _ in 0..20 {
        link.send(&cmd).unwrap();
        assert!(
            link.recv(Duration::from_millis(40)).unwrap().is_none(),
            "corrupted reply accepted"
        );
    }
    let stats = link.stats();
    assert_eq!(stats.replies, 0);
    let d = stats.decoder;
    assert!(
        d.bad_checksum + d.bad_escape + d.short_skipped >= 15,
        "{d:?}"
    );
    // Garbage before every reply: every reply still decodes.
    sim.set_faults(Faults {
        garbage_prob: 1.0,
        ..Faults::default()
    })
    .unwrap();
    for _ in 0..20 {
        assert!(ask(&mut link, &cmd).is_some(), "reply lost to garbage");
    }
    assert_eq!(sim.snapshot().garbage_bursts, 20);
}

#[test]
fn fault_stalled_joint() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    sim.set_faults(Faults {
        stalled: [false, true, false, false, false, false],
        ..Faults::default()
    })
    .unwrap();
    let mut link = open(&sim);
    let r = drive(
        &mut link,
        [40.0, 40.0, 40.0, 40.0, 40.0, -40.0],
        ReplyVariant::V3,
        Duration::from_millis(500),
    );
    assert!(r.positions_deg()[1].abs() < 0.1, "stalled joint moved");
    assert!((r.positions_deg()[0] - 40.0).abs() < 1.0);
    assert!(r.joint_overridden(1) && !r.joint_overridden(0));
    // Faults out of range are refused, and the ones in force stay.
    let mut bad = Faults::default();
    bad.slack_deg[2] = f32::NAN;
    assert!(sim.set_faults(bad).is_err());
    assert!(sim.faults().stalled[1], "the stall is still in force");
}

#[test]
fn fault_disconnect_and_reconnect() {
    let dir = tempfile::tempdir().unwrap();
    let link_path = dir.path().join("hand");
    let cfg = SimConfig {
        link_path: Some(link_path.clone()),
        ..SimConfig::default()
    };
    let sim = SimHand::spawn(cfg).unwrap();
    assert_eq!(sim.path(), link_path);
    let first_pty = sim.pty_path();
    let mut link = open(&sim);
    let cmd = Command::position_deg(&[1.0; 6], ReplyVariant::V3);
    assert!(ask(&mut link, &cmd).is_some());
    sim.disconnect(Some(Duration::from_millis(300)));
    // The client sees the hang-up as an I/O error on its next read or write.
    let t0 = Instant::now();
    let mut failed = false;
    while t0.elapsed() < Duration::from_secs(3) {
        if link.send(&cmd).is_err() || link.recv(Duration::from_millis(20)).is_err() {
            failed = true;
            break;
        }
    }
    assert!(failed, "disconnect not noticed");
    assert_eq!(link.state(Instant::now()), LinkState::Disconnected);
    assert!(link.send(&cmd).is_err());
    assert!(!sim.snapshot().connected);
    // Reconnect through the stable symlink once the new pty exists.
    let t0 = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(50));
        if link.reconnect().is_ok() {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(5), "never reconnected");
    }
    assert!(ask(&mut link, &cmd).is_some());
    let snap = sim.snapshot();
    assert!(snap.connected);
    assert_eq!(snap.ptys_opened, 2);
    assert!(link.stats().opens >= 2);
    let _ = first_pty;
    drop(sim);
    assert!(!link_path.exists(), "symlink removed on drop");
}

#[test]
fn client_can_reopen_the_same_pty() {
    let sim = SimHand::spawn(SimConfig::default()).unwrap();
    for _ in 0..3 {
        let mut link = open(&sim);
        assert!(
            ask(
                &mut link,
                &Command::ReadOnly {
                    variant: ReplyVariant::V1
                }
            )
            .is_some()
        );
    }
    let mut link = open(&sim);
    link.reconnect().unwrap();
    assert!(
        ask(
            &mut link,
            &Command::ReadOnly {
                variant: ReplyVariant::V2
            }
        )
        .is_some()
    );
}

#[test]
fn the_link_path_is_never_taken_from_someone_else() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("precious");
    std::fs::write(&file, b"keep").unwrap();
    let spawn = |link: &std::path::Path| {
        SimHand::spawn(SimConfig {
            link_path: Some(link.to_path_buf()),
            ..SimConfig::default()
        })
    };
    assert!(matches!(
        spawn(&file),
        Err(autograsp_hand::sim::SimError::LinkTaken { .. })
    ));
    assert_eq!(std::fs::read(&file).unwrap(), b"keep");
    let foreign = dir.path().join("foreign");
    std::os::unix::fs::symlink(&file, &foreign).unwrap();
    assert!(spawn(&foreign).is_err());
    assert_eq!(std::fs::read_link(&foreign).unwrap(), file);
    // A link the simulator made is removed on drop; if someone replaced
    // it meanwhile, theirs stays.
    let ours = dir.path().join("ours");
    let sim = spawn(&ours).unwrap();
    std::fs::remove_file(&ours).unwrap();
    std::fs::write(&ours, b"theirs").unwrap();
    drop(sim);
    assert_eq!(std::fs::read(&ours).unwrap(), b"theirs");
}

#[test]
fn fault_probabilities_outside_0_1_are_refused() {
    for p in [5.0, -0.1, f64::NAN, f64::INFINITY] {
        let r = SimHand::spawn(SimConfig {
            faults: Faults {
                corrupt_reply_prob: p,
                ..Faults::default()
            },
            ..SimConfig::default()
        });
        assert!(
            matches!(r, Err(autograsp_hand::sim::SimError::Setting { .. })),
            "{p}"
        );
    }
}
