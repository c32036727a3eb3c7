use super::*;
use proptest::prelude::*;

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("test hex"))
        .collect()
}

const TARGETS_30: [f32; 6] = [30.0, 30.0, 30.0, 30.0, 30.0, -30.0];
const TARGETS_12_3: [f32; 6] = [12.3, 12.3, 12.3, 12.3, 12.3, -12.3];
const REAL_V3: &str = "12 E7 27 11 00 62 2F 2B 00 D5 32 26 00 A1 31 E1 FF 8C 2B AC FF B2 DC FB FF \
                       65 0C EE 08 A7 01 24 FA 10 F6 C6 03 00 4E";

#[test]
fn worked_example_position_v1() {
    let raw = hex("50 10 99 19 99 19 99 19 99 19 99 19 67 E6 D9");
    let stuffed = hex("7E 50 10 99 19 99 19 99 19 99 19 99 19 67 E6 D9 7E");
    let cmd = Command::position_deg(&TARGETS_30, ReplyVariant::V1);
    assert_eq!(cmd.encode_raw(DEFAULT_ADDRESS), raw);
    assert_eq!(cmd.encode(DEFAULT_ADDRESS), stuffed);
    assert_eq!(stuff(&raw), stuffed);
    assert_eq!(unstuff(&stuffed).unwrap(), raw);
    let dec = Command::decode_raw(&raw).unwrap();
    assert_eq!(dec.address, 0x50);
    assert_eq!(dec.command, cmd);
    assert_eq!(position_to_raw(30.0), 6553);
    assert_eq!(position_to_raw(-30.0), -6553);
}

#[test]
fn worked_example_position_v3() {
    let raw = Command::position_deg(&TARGETS_30, ReplyVariant::V3).encode_raw(DEFAULT_ADDRESS);
    assert_eq!(raw[1], 0x12);
    assert_eq!(raw[14], 0xD7);
    assert_eq!(&raw[2..14], &hex("99 19 99 19 99 19 99 19 99 19 67 E6")[..]);
}

#[test]
fn worked_example_escapes() {
    let raw = hex("50 10 7E 0A 7E 0A 7E 0A 7E 0A 7E 0A 82 F5 81");
    let stuffed = hex("7E 50 10 7D 5E 0A 7D 5E 0A 7D 5E 0A 7D 5E 0A 7D 5E 0A 82 F5 81 7E");
    let cmd = Command::position_deg(&TARGETS_12_3, ReplyVariant::V1);
    assert_eq!(position_to_raw(12.3), 0x0A7E);
    assert_eq!(cmd.encode_raw(DEFAULT_ADDRESS), raw);
    assert_eq!(cmd.encode(DEFAULT_ADDRESS), stuffed);
    assert_eq!(unstuff(&stuffed).unwrap(), raw);
    let mut dec = FrameDecoder::for_commands();
    assert_eq!(dec.feed(&stuffed), vec![raw]);
}

#[test]
fn worked_example_misc_frames() {
    let ro = Command::ReadOnly {
        variant: ReplyVariant::V3,
    };
    assert_eq!(ro.encode_raw(0x50), hex("50 A2 0E"));
    assert_eq!(ro.encode(0x50), hex("7E 50 A2 0E 7E"));
    assert_eq!(Command::LeaveApi.encode_raw(0x50), hex("50 7C 34"));
    assert_eq!(Command::UpsamplingOn.encode_raw(0x50)[1], 0xC2);
    assert_eq!(Command::UpsamplingOff.encode_raw(0x50)[1], 0xC3);
    let grip = Command::Grip {
        grip: 3,
        speed: 200,
    };
    let raw = grip.encode_raw(0x50);
    assert_eq!(&raw[..4], &[0x50, 0x1D, 3, 200]);
    assert!(checksum_ok(&raw));
    for v in ReplyVariant::ALL {
        let h = Command::ReadOnly { variant: v }.header();
        assert_eq!(h, 0xA0 + v.nibble());
    }
}

#[test]
fn headers_for_every_mode_and_variant() {
    let table = [
        (ControlMode::Position, [0x10, 0x11, 0x12]),
        (ControlMode::Velocity, [0x20, 0x21, 0x22]),
        (ControlMode::Torque, [0x30, 0x31, 0x32]),
        (ControlMode::Duty, [0x40, 0x41, 0x42]),
    ];
    for (mode, headers) in table {
        for (variant, header) in ReplyVariant::ALL.into_iter().zip(headers) {
            let cmd = Command::Control {
                mode,
                variant,
                values: [0; 6],
            };
            assert_eq!(cmd.header(), header);
        }
    }
}

#[test]
fn real_v3_capture_decodes() {
    let raw = hex(REAL_V3);
    assert_eq!(raw.len(), V3_REPLY_LEN);
    let reply = Reply::decode_raw(&raw).unwrap();
    assert_eq!(reply.variant(), ReplyVariant::V3);
    assert_eq!(reply.header, 0x12);
    let expected = [46.76, 55.53, 59.57, 58.16, 51.03, -41.37];
    for (got, want) in reply.positions_deg().iter().zip(expected) {
        assert!((got - want).abs() < 0.005, "{got} vs {want}");
    }
    let ReplyData::V3 {
        currents,
        rotor_velocities,
    } = reply.data
    else {
        panic!("not V3")
    };
    assert_eq!(currents, [17, 43, 38, -31, -84, -5]);
    assert_eq!(rotor_velocities, [3173, 2286, 423, -1500, -2544, 966]);
    assert_eq!(reply.status, 0);
    let amps = reply.currents_a().unwrap();
    assert!((amps[0] - 17.0 / 620.606).abs() < 1e-6);
    let rotor = reply.rotor_velocities_rad_s().unwrap();
    assert_eq!(rotor[0], 3173.0 / 4.0);
    let joint = reply.joint_velocities_rad_s().unwrap();
    assert!((joint[0] - 3173.0 / 4.0 / 649.0).abs() < 1e-5);
    assert!((joint[5] - 966.0 / 4.0 / 162.45).abs() < 1e-5);
    assert!(reply.touch_raw().is_none());
    // Encoding gives the capture back byte for byte, and so does stuffing.
    assert_eq!(reply.encode_raw(), raw);
    assert_eq!(reply.encode(), stuff(&raw));
    let mut dec = FrameDecoder::new();
    assert_eq!(dec.feed(&stuff(&raw)), vec![raw]);
}

#[test]
fn touch_packing_example() {
    let mut values = [0u16; NUM_TOUCH];
    values[0] = 0x123;
    values[1] = 0x456;
    let packed = pack_touch(&values);
    assert_eq!(&packed[..3], &[0x23, 0x61, 0x45]);
    assert!(packed[3..].iter().all(|&b| b == 0));
    assert_eq!(unpack_touch(&packed), values);
}

#[test]
fn touch_force_constants() {
    assert_eq!(touch_to_newtons(0), 0.0);
    assert!((touch_to_newtons(1) - 0.88).abs() < 0.01);
    assert!((touch_to_newtons(1000) - 3.26).abs() < 0.01);
    assert!((touch_to_newtons(4095) - 6.96).abs() < 0.01);
}

#[test]
fn scales_truncate_and_clamp() {
    assert_eq!(position_to_raw(150.0), 32767);
    assert_eq!(position_to_raw(1000.0), 32767);
    assert_eq!(position_to_raw(-1000.0), -32767);
    assert_eq!(position_to_raw(f32::NAN), 0);
    assert_eq!(position_to_raw(0.004), 0);
    assert_eq!(position_to_raw(-0.004), 0);
    // 0.01° = 2.18 raw → 2; -0.01° → -2 (toward zero, not floor).
    assert_eq!(position_to_raw(0.01), 2);
    assert_eq!(position_to_raw(-0.01), -2);
    assert_eq!(velocity_to_raw(3000.0), 32767);
    assert_eq!(velocity_to_raw(100.0), 1092);
    assert_eq!(torque_to_raw(1.0), 620);
    assert_eq!(torque_to_raw(-1.0), -620);
    assert_eq!(duty_to_raw(100.0), 3546);
    assert_eq!(duty_to_raw(50.5), 1790);
    assert!((raw_to_velocity(1092) - 99.98).abs() < 0.01);
    assert!((raw_to_duty(3546) - 100.0).abs() < 1e-4);
}

fn sample_reply(variant: ReplyVariant, seed: u16) -> Reply {
    let positions = std::array::from_fn(|j| (seed as i16).wrapping_mul(j as i16 + 3));
    let second = std::array::from_fn(|j| (seed as i16).wrapping_sub(j as i16 * 1000));
    let touch = std::array::from_fn(|i| (seed.wrapping_mul(i as u16 + 1)) & 0x0FFF);
    let data = match variant {
        ReplyVariant::V1 => ReplyData::V1 {
            currents: second,
            touch,
        },
        ReplyVariant::V2 => ReplyData::V2 {
            rotor_velocities: second,
            touch,
        },
        ReplyVariant::V3 => ReplyData::V3 {
            currents: second,
            rotor_velocities: positions,
        },
    };
    Reply {
        header: 0x10 | variant.nibble(),
        positions,
        data,
        status: (seed & 0x3F) as u8,
    }
}

#[test]
fn reply_round_trips_every_variant() {
    for variant in ReplyVariant::ALL {
        for seed in [0u16, 1, 0x7E7D, 0xFFFF, 12345] {
            let reply = sample_reply(variant, seed);
            let raw = reply.encode_raw();
            assert_eq!(raw.len(), variant.reply_len());
            assert!(checksum_ok(&raw));
            assert_eq!(Reply::decode_raw(&raw).unwrap(), reply);
            let stuffed = reply.encode();
            assert_eq!(unstuff(&stuffed).unwrap(), raw);
            let mut dec = FrameDecoder::new();
            let frames = dec.feed(&stuffed);
            assert_eq!(frames.len(), 1);
            assert_eq!(Reply::decode_raw(&frames[0]).unwrap(), reply);
            for j in 0..NUM_JOINTS {
                assert_eq!(reply.joint_overridden(j), reply.status & (1 << j) != 0);
            }
            assert_eq!(reply.touch_raw().is_some(), variant.has_touch());
            assert_eq!(reply.currents_a().is_some(), variant != ReplyVariant::V2);
            assert_eq!(
                reply.rotor_velocities_rad_s().is_some(),
                variant != ReplyVariant::V1
            );
        }
    }
}

#[test]
fn command_round_trips_every_kind() {
    let values = [0, 1, -1, 0x7E7D, -32767, 32767];
    let mut commands = vec![
        Command::UpsamplingOn,
        Command::UpsamplingOff,
        Command::LeaveApi,
        Command::Grip {
            grip: 0x7E,
            speed: 0x7D,
        },
    ];
    for variant in ReplyVariant::ALL {
        commands.push(Command::ReadOnly { variant });
        for mode in [
            ControlMode::Position,
            ControlMode::Velocity,
            ControlMode::Torque,
            ControlMode::Duty,
        ] {
            commands.push(Command::Control {
                mode,
                variant,
                values,
            });
        }
    }
    for cmd in commands {
        for address in [0x50u8, 0x7E, 0x00] {
            let raw = cmd.encode_raw(address);
            assert!(checksum_ok(&raw));
            let dec = Command::decode_raw(&raw).unwrap();
            assert_eq!(
                dec,
                AddressedCommand {
                    address,
                    command: cmd
                }
            );
            let mut d = FrameDecoder::for_commands();
            assert_eq!(d.feed(&cmd.encode(address)), vec![raw]);
        }
    }
}

#[test]
fn physical_unit_constructors() {
    let cmd = Command::position_deg(&TARGETS_30, ReplyVariant::V2);
    let back = cmd.position_targets_deg().unwrap();
    for (b, t) in back.iter().zip(TARGETS_30) {
        assert!((b - t).abs() < 0.01);
    }
    let v = Command::velocity_deg_s(&[100.0; 6], ReplyVariant::V1);
    assert!(
        matches!(v, Command::Control { mode: ControlMode::Velocity, values, .. } if values == [1092; 6])
    );
    let t = Command::torque_amps(&[1.0; 6], ReplyVariant::V1);
    assert!(
        matches!(t, Command::Control { mode: ControlMode::Torque, values, .. } if values == [620; 6])
    );
    let d = Command::duty_percent(&[100.0; 6], ReplyVariant::V1);
    assert!(
        matches!(d, Command::Control { mode: ControlMode::Duty, values, .. } if values == [3546; 6])
    );
    assert!(v.position_targets_deg().is_none());
}

#[test]
fn decode_errors() {
    assert!(matches!(
        Reply::decode_raw(&[0x12, 0x00, 0xEE]),
        Err(ProtocolError::WrongLength { .. })
    ));
    let mut raw = hex(REAL_V3);
    raw[5] ^= 1;
    assert!(matches!(
        Reply::decode_raw(&raw),
        Err(ProtocolError::BadChecksum { .. })
    ));
    let mut bad_variant = hex(REAL_V3);
    bad_variant[0] = 0x13;
    let n = bad_variant.len();
    bad_variant[n - 1] = checksum(&bad_variant[..n - 1]);
    assert_eq!(
        Reply::decode_raw(&bad_variant),
        Err(ProtocolError::UnknownVariant(0x13))
    );
    let mut unknown = vec![0x50, 0x55];
    unknown.push(checksum(&unknown));
    assert_eq!(
        Command::decode_raw(&unknown),
        Err(ProtocolError::UnknownHeader(0x55))
    );
    assert_eq!(unstuff(&[0x50, 0x7E]), Err(ProtocolError::MissingDelimiter));
    assert_eq!(
        unstuff(&[0x7E, 0x7D, 0x11, 0x7E]),
        Err(ProtocolError::BadEscape(0x11))
    );
    assert_eq!(
        unstuff(&[0x7E, 0x50, 0x7E, 0x51, 0x7E]),
        Err(ProtocolError::UnexpectedDelimiter)
    );
}

#[test]
fn decoder_resynchronises() {
    let a = sample_reply(ReplyVariant::V1, 7).encode();
    let b = sample_reply(ReplyVariant::V3, 9).encode();
    let c = sample_reply(ReplyVariant::V2, 0x7E7E).encode();
    let mut stream = vec![0x00, 0x13, 0x7D, 0xFF]; // garbage before any frame
    stream.extend_from_slice(&a);
    stream.extend_from_slice(&[0x7E, 0x00, 0x7E]); // stray 00 in a frame of its own
    stream.extend_from_slice(&b[..20]); // truncated frame
    stream.extend_from_slice(&c);
    stream.extend_from_slice(&[1, 2, 3, 4, 5]); // trailing garbage
    stream.extend_from_slice(&b);
    let mut dec = FrameDecoder::new();
    // Feed in awkward chunk sizes.
    let mut frames = Vec::new();
    for chunk in stream.chunks(7) {
        dec.push(chunk, &mut frames);
    }
    let replies: Vec<Reply> = frames
        .iter()
        .map(|f| Reply::decode_raw(f).unwrap())
        .collect();
    assert_eq!(
        replies,
        vec![
            sample_reply(ReplyVariant::V1, 7),
            sample_reply(ReplyVariant::V2, 0x7E7E),
            sample_reply(ReplyVariant::V3, 9),
        ]
    );
    let s = dec.stats();
    assert_eq!(s.frames, 3);
    assert_eq!(s.garbage_bytes, 4);
    assert_eq!(s.short_skipped, 1);
    assert!(s.bad_checksum >= 2, "{s:?}");
}

#[test]
fn decoder_skips_short_frames_and_counts_bad_escapes() {
    let mut dec = FrameDecoder::new();
    // "50 A2 0E" is a valid 3-byte frame, but a reply receiver skips it.
    assert!(dec.feed(&hex("7E 50 A2 0E 7E")).is_empty());
    assert_eq!(dec.stats().short_skipped, 1);
    let mut cmd_dec = FrameDecoder::for_commands();
    assert_eq!(cmd_dec.feed(&hex("7E 50 A2 0E 7E")), vec![hex("50 A2 0E")]);
    // Invalid escape then a valid frame.
    let good = sample_reply(ReplyVariant::V3, 3).encode();
    let mut stream = hex("7E 12 7D 33 44 55 66");
    stream.extend_from_slice(&good);
    let frames = dec.feed(&stream);
    assert_eq!(frames.len(), 1);
    assert_eq!(dec.stats().bad_escape, 1);
    // Oversize frame is dropped, following frame still accepted.
    let mut long = vec![0x7E];
    long.extend(std::iter::repeat_n(0x01, 300));
    long.extend_from_slice(&good);
    let frames = dec.feed(&long);
    assert_eq!(frames.len(), 1);
    assert_eq!(dec.stats().oversize, 1);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    /// Random bytes in random chunks: no panic, and every accepted frame has
    /// a valid checksum and a sane length.
    #[test]
    fn random_bytes_never_yield_bad_frames(
        bytes in proptest::collection::vec(any::<u8>(), 0..2048),
        chunk in 1usize..64,
    ) {
        let mut dec = FrameDecoder::new();
        let mut frames = Vec::new();
        for c in bytes.chunks(chunk) {
            dec.push(c, &mut frames);
        }
        for f in &frames {
            prop_assert!(checksum_ok(f));
            prop_assert!(f.len() >= 4 && f.len() <= FrameDecoder::DEFAULT_MAX_LEN);
            let _ = Reply::decode_raw(f);
            let _ = Command::decode_raw(f);
        }
        prop_assert_eq!(dec.stats().frames as usize, frames.len());
    }

    /// Random delimiter-heavy bytes (so that frames actually close).
    #[test]
    fn delimiter_heavy_random_bytes(
        bytes in proptest::collection::vec(prop_oneof![Just(0x7Eu8), Just(0x7Du8), any::<u8>()], 0..1024),
    ) {
        let mut dec = FrameDecoder::for_commands();
        for f in dec.feed(&bytes) {
            prop_assert!(checksum_ok(&f));
            prop_assert!(f.len() >= 3);
        }
    }

    /// A stream of valid replies with one frame corrupted (byte flips,
    /// insertions, deletions): every frame after the corrupted one is
    /// recovered exactly, every accepted frame has a valid checksum, and the
    /// frames before it are untouched.
    #[test]
    fn corruption_is_contained(
        seeds in proptest::collection::vec((0usize..3, any::<u16>()), 2..8),
        victim in any::<prop::sample::Index>(),
        edits in proptest::collection::vec((0u8..3, any::<prop::sample::Index>(), any::<u8>()), 1..6),
        chunk in 1usize..50,
    ) {
        let replies: Vec<Reply> = seeds
            .iter()
            .map(|&(v, s)| sample_reply(ReplyVariant::ALL[v], s))
            .collect();
        let victim = victim.index(replies.len());
        let mut stream = Vec::new();
        for (i, r) in replies.iter().enumerate() {
            let mut wire = r.encode();
            if i == victim {
                // Corrupt the interior only (between the delimiters).
                let mut interior = wire[1..wire.len() - 1].to_vec();
                for &(kind, at, byte) in &edits {
                    if interior.is_empty() { break; }
                    let at = at.index(interior.len());
                    match kind {
                        0 => interior[at] ^= byte | 1,
                        1 => interior.insert(at, byte),
                        _ => { interior.remove(at); }
                    }
                }
                wire = [vec![0x7E], interior, vec![0x7E]].concat();
            }
            stream.extend_from_slice(&wire);
        }
        let mut dec = FrameDecoder::new();
        let mut frames = Vec::new();
        for c in stream.chunks(chunk) {
            dec.push(c, &mut frames);
        }
        for f in &frames {
            prop_assert!(checksum_ok(f));
        }
        let decoded: Vec<Reply> = frames.iter().filter_map(|f| Reply::decode_raw(f).ok()).collect();
        // Before the victim: all present, in order.
        prop_assert_eq!(&decoded[..victim], &replies[..victim]);
        // After the victim: all present, in order, at the end of the output.
        let after = &replies[victim + 1..];
        prop_assert!(decoded.len() >= victim + after.len());
        prop_assert_eq!(&decoded[decoded.len() - after.len()..], after);
    }

    /// Positions in range survive a command round trip to within one raw
    /// step, and truncation is toward zero.
    #[test]
    fn position_scale_round_trip(deg in -150.0f32..150.0) {
        let raw = position_to_raw(deg);
        let back = raw_to_position(raw);
        prop_assert!((back - deg).abs() <= 150.0 / 32767.0 + 1e-4);
        prop_assert!(back.abs() <= deg.abs() + 1e-4);
    }

    /// Touch values survive packing for any 12-bit input.
    #[test]
    fn touch_round_trip(values in proptest::array::uniform30(0u16..4096)) {
        prop_assert_eq!(unpack_touch(&pack_touch(&values)), values);
    }
}
