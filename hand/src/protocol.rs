//! The PSYONIC Ability Hand UART protocol (`shared/spec/ABILITY_HAND.md`).
//!
//! Everything here is pure byte manipulation with no I/O: byte stuffing,
//! checksums, command frames to the hand, reply frames from the hand (both
//! decoding and, for the simulator, encoding) and a streaming
//! [`FrameDecoder`] that turns an arbitrary byte stream into checksum-valid
//! raw frames.
//!
//! Terminology: a *raw* frame is the unstuffed byte sequence including its
//! trailing checksum byte; a *stuffed* frame is what travels on the wire:
//! `0x7E`, the escaped raw bytes, `0x7E`.

use thiserror::Error;

/// Frame delimiter, sent before and after every stuffed frame.
pub const FRAME_DELIMITER: u8 = 0x7E;
/// Escape byte: the next byte on the wire is the raw byte XOR [`ESCAPE_XOR`].
pub const ESCAPE: u8 = 0x7D;
/// Value XORed into an escaped byte.
pub const ESCAPE_XOR: u8 = 0x20;
/// Default slave address of the hand.
pub const DEFAULT_ADDRESS: u8 = 0x50;
/// Number of actuated joints.
pub const NUM_JOINTS: usize = 6;
/// Number of fingertip touch sensor sites.
pub const NUM_TOUCH: usize = 30;
/// Bytes of packed touch data in a V1/V2 reply (30 × 12 bit).
pub const TOUCH_BYTES: usize = 45;
/// Raw length (checksum included) of a control frame to the hand.
pub const CONTROL_FRAME_LEN: usize = 15;
/// Raw length (checksum included) of a V1 or V2 reply.
pub const V12_REPLY_LEN: usize = 72;
/// Raw length (checksum included) of a V3 reply.
pub const V3_REPLY_LEN: usize = 39;
/// Joint names in protocol order (the order of every per-joint array).
pub const JOINT_NAMES: [&str; NUM_JOINTS] = [
    "index",
    "middle",
    "ring",
    "pinky",
    "thumb_flexor",
    "thumb_rotator",
];
/// Index of the thumb rotator, the one joint that moves with negative angles.
pub const THUMB_ROTATOR: usize = 5;
/// Allowed joint ranges in degrees, `(min, max)` per joint (spec: fingers and
/// thumb flexor 0..100°, thumb rotator −100..0°).
pub const JOINT_RANGES_DEG: [(f32, f32); NUM_JOINTS] = [
    (0.0, 100.0),
    (0.0, 100.0),
    (0.0, 100.0),
    (0.0, 100.0),
    (0.0, 100.0),
    (-100.0, 0.0),
];
/// The fully open hand: 0° on every joint.
pub const OPEN_POSITION_DEG: [f32; NUM_JOINTS] = [0.0; NUM_JOINTS];
/// Gear ratio between rotor and joint for the fingers and the thumb flexor.
pub const FINGER_GEAR_RATIO: f32 = 649.0;
/// Gear ratio between rotor and joint for the thumb rotator.
pub const ROTATOR_GEAR_RATIO: f32 = 162.45;

/// Errors from encoding or decoding protocol frames.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ProtocolError {
    /// The 8-bit sum of the raw frame is not zero.
    #[error("bad checksum: frame sums to {sum:#04x} instead of 0")]
    BadChecksum {
        /// The 8-bit sum of every byte of the frame, checksum included.
        sum: u8,
    },
    /// The frame length does not match what its header announces.
    #[error("{what}: expected {expected} raw bytes, got {got}")]
    WrongLength {
        /// What kind of frame was being decoded.
        what: &'static str,
        /// Expected raw length, checksum included.
        expected: usize,
        /// Actual raw length.
        got: usize,
    },
    /// A command header byte that the protocol does not define.
    #[error("unknown command header {0:#04x}")]
    UnknownHeader(u8),
    /// A reply header whose low nibble is not 0, 1 or 2.
    #[error("reply header {0:#04x} has no known reply variant (low nibble 0, 1 or 2)")]
    UnknownVariant(u8),
    /// A stuffed frame that does not start and end with `0x7E`.
    #[error("stuffed frame does not start and end with 0x7E")]
    MissingDelimiter,
    /// `0x7D` followed by a byte that does not unescape to `0x7E` or `0x7D`.
    #[error("invalid escape sequence 0x7D {0:#04x}")]
    BadEscape(u8),
    /// A `0x7E` inside a stuffed frame, or a frame ending in a lone `0x7D`.
    #[error("delimiter or dangling escape inside a stuffed frame")]
    UnexpectedDelimiter,
    /// A frame too short to hold even a header and checksum.
    #[error("frame of {0} bytes is too short")]
    TooShort(usize),
}

/// Checksum byte for `bytes`: the value that makes the 8-bit sum of
/// `bytes` followed by it equal to zero.
pub fn checksum(bytes: &[u8]) -> u8 {
    sum8(bytes).wrapping_neg()
}

/// Whether a raw frame (checksum included) sums to zero modulo 256.
pub fn checksum_ok(raw: &[u8]) -> bool {
    sum8(raw) == 0
}

fn sum8(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |acc, b| acc.wrapping_add(*b))
}

fn verify_checksum(raw: &[u8]) -> Result<(), ProtocolError> {
    match sum8(raw) {
        0 => Ok(()),
        sum => Err(ProtocolError::BadChecksum { sum }),
    }
}

/// Appends the stuffed form of `raw` (delimiters included) to `out`.
pub fn stuff_into(raw: &[u8], out: &mut Vec<u8>) {
    out.reserve(raw.len() + 4);
    out.push(FRAME_DELIMITER);
    for &b in raw {
        if b == FRAME_DELIMITER || b == ESCAPE {
            out.push(ESCAPE);
            out.push(b ^ ESCAPE_XOR);
        } else {
            out.push(b);
        }
    }
    out.push(FRAME_DELIMITER);
}

/// Returns the stuffed form of `raw`: `0x7E`, escaped bytes, `0x7E`.
pub fn stuff(raw: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(raw.len() + 4);
    stuff_into(raw, &mut out);
    out
}

/// Unstuffs exactly one stuffed frame (with both delimiters) back to raw
/// bytes. The checksum is not checked here.
pub fn unstuff(stuffed: &[u8]) -> Result<Vec<u8>, ProtocolError> {
    let inner = match stuffed {
        [FRAME_DELIMITER, inner @ .., FRAME_DELIMITER] => inner,
        _ => return Err(ProtocolError::MissingDelimiter),
    };
    let mut out = Vec::with_capacity(inner.len());
    let mut bytes = inner.iter();
    while let Some(&b) = bytes.next() {
        match b {
            FRAME_DELIMITER => return Err(ProtocolError::UnexpectedDelimiter),
            ESCAPE => {
                let next = *bytes.next().ok_or(ProtocolError::UnexpectedDelimiter)?;
                let v = next ^ ESCAPE_XOR;
                if v != FRAME_DELIMITER && v != ESCAPE {
                    return Err(ProtocolError::BadEscape(next));
                }
                out.push(v);
            }
            _ => out.push(b),
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------
// Scales

/// Truncates toward zero and clamps to ±32767 (NaN maps to 0).
fn to_raw(x: f64) -> i16 {
    if x.is_nan() {
        0
    } else {
        // `as` saturates, the clamp keeps -32768 out as the spec asks.
        x.trunc().clamp(-32767.0, 32767.0) as i16
    }
}

/// Joint position in degrees to the protocol's raw value (`deg × 32767 / 150`).
pub fn position_to_raw(deg: f32) -> i16 {
    to_raw(f64::from(deg) * 32767.0 / 150.0)
}

/// Raw position to degrees (`raw × 150 / 32767`).
pub fn raw_to_position(raw: i16) -> f32 {
    (f64::from(raw) * 150.0 / 32767.0) as f32
}

/// Joint velocity in degrees per second to raw (`deg/s × 32767 / 3000`).
pub fn velocity_to_raw(deg_per_s: f32) -> i16 {
    to_raw(f64::from(deg_per_s) * 32767.0 / 3000.0)
}

/// Raw velocity command to degrees per second.
pub fn raw_to_velocity(raw: i16) -> f32 {
    (f64::from(raw) * 3000.0 / 32767.0) as f32
}

/// Motor current in amperes to raw (`A × 620.606`).
pub fn torque_to_raw(amps: f32) -> i16 {
    to_raw(f64::from(amps) * 620.606)
}

/// Raw current (command or reply) to amperes (`raw / 620.606`).
pub fn raw_to_current(raw: i16) -> f32 {
    (f64::from(raw) / 620.606) as f32
}

/// Duty cycle in percent to raw (`percent × 3546 / 100`).
pub fn duty_to_raw(percent: f32) -> i16 {
    to_raw(f64::from(percent) * 3546.0 / 100.0)
}

/// Raw duty command to percent.
pub fn raw_to_duty(raw: i16) -> f32 {
    (f64::from(raw) * 100.0 / 3546.0) as f32
}

/// Raw rotor velocity to rad/s (`raw / 4`).
pub fn raw_to_rotor_velocity(raw: i16) -> f32 {
    f32::from(raw) / 4.0
}

/// Rotor rad/s to joint rad/s for joint `joint` (divides by the gear ratio).
pub fn rotor_to_joint_velocity(joint: usize, rotor_rad_s: f32) -> f32 {
    if joint == THUMB_ROTATOR {
        rotor_rad_s / ROTATOR_GEAR_RATIO
    } else {
        rotor_rad_s / FINGER_GEAR_RATIO
    }
}

/// A raw 12-bit touch reading to newtons with the ICD's uncalibrated
/// constants (`V = D·3.3/4096`, `R = 33000/V + 10000`, `F = 121591/R +
/// 0.878894`); a reading of 0 is 0 N.
pub fn touch_to_newtons(raw: u16) -> f32 {
    let d = f64::from(raw & 0x0FFF);
    if d == 0.0 {
        return 0.0;
    }
    let v = d * 3.3 / 4096.0;
    let r = 33000.0 / v + 10000.0;
    (121591.0 / r + 0.878894) as f32
}

/// Packs 30 touch readings (12 bits each, higher bits ignored) into 45 bytes,
/// two values per three bytes, little-endian.
pub fn pack_touch(values: &[u16; NUM_TOUCH]) -> [u8; TOUCH_BYTES] {
    let mut out = [0u8; TOUCH_BYTES];
    for (pair, bytes) in values.chunks_exact(2).zip(out.chunks_exact_mut(3)) {
        let (v0, v1) = (pair[0] & 0x0FFF, pair[1] & 0x0FFF);
        bytes[0] = (v0 & 0xFF) as u8;
        bytes[1] = ((v0 >> 8) as u8 & 0x0F) | (((v1 & 0x0F) as u8) << 4);
        bytes[2] = (v1 >> 4) as u8;
    }
    out
}

/// Unpacks 45 bytes of touch data into 30 12-bit readings.
pub fn unpack_touch(bytes: &[u8; TOUCH_BYTES]) -> [u16; NUM_TOUCH] {
    let mut out = [0u16; NUM_TOUCH];
    for (pair, b) in out.chunks_exact_mut(2).zip(bytes.chunks_exact(3)) {
        pair[0] = u16::from(b[0]) | (u16::from(b[1] & 0x0F) << 8);
        pair[1] = u16::from(b[1] >> 4) | (u16::from(b[2]) << 4);
    }
    out
}

// ---------------------------------------------------------------------------
// Commands

/// Which reply the hand sends back: the low nibble of the command header
/// (0, 1, 2 for V1, V2, V3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ReplyVariant {
    /// Positions, motor currents and touch data (72 raw bytes).
    V1,
    /// Positions, rotor velocities and touch data (72 raw bytes).
    V2,
    /// Positions, motor currents and rotor velocities, no touch (39 raw bytes).
    V3,
}

impl ReplyVariant {
    /// All variants, in nibble order.
    pub const ALL: [ReplyVariant; 3] = [ReplyVariant::V1, ReplyVariant::V2, ReplyVariant::V3];

    /// The header's low nibble for this variant.
    pub fn nibble(self) -> u8 {
        match self {
            ReplyVariant::V1 => 0,
            ReplyVariant::V2 => 1,
            ReplyVariant::V3 => 2,
        }
    }

    /// The variant encoded in a header's low nibble, if any.
    pub fn from_header(header: u8) -> Option<Self> {
        match header & 0x0F {
            0 => Some(ReplyVariant::V1),
            1 => Some(ReplyVariant::V2),
            2 => Some(ReplyVariant::V3),
            _ => None,
        }
    }

    /// Raw reply length (checksum included) of this variant.
    pub fn reply_len(self) -> usize {
        match self {
            ReplyVariant::V1 | ReplyVariant::V2 => V12_REPLY_LEN,
            ReplyVariant::V3 => V3_REPLY_LEN,
        }
    }

    /// Whether replies of this variant carry touch data.
    pub fn has_touch(self) -> bool {
        !matches!(self, ReplyVariant::V3)
    }
}

/// What the six values of a control frame mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControlMode {
    /// Target positions (`deg × 32767 / 150`).
    Position,
    /// Target velocities (`deg/s × 32767 / 3000`).
    Velocity,
    /// Target motor currents (`A × 620.606`).
    Torque,
    /// Motor duty cycles (`percent × 3546 / 100`).
    Duty,
}

impl ControlMode {
    /// The header's high nibble for this mode (`0x10`, `0x20`, `0x30`, `0x40`).
    pub fn base(self) -> u8 {
        match self {
            ControlMode::Position => 0x10,
            ControlMode::Velocity => 0x20,
            ControlMode::Torque => 0x30,
            ControlMode::Duty => 0x40,
        }
    }

    fn from_base(base: u8) -> Option<Self> {
        match base {
            0x10 => Some(ControlMode::Position),
            0x20 => Some(ControlMode::Velocity),
            0x30 => Some(ControlMode::Torque),
            0x40 => Some(ControlMode::Duty),
            _ => None,
        }
    }
}

const HEADER_READ_ONLY: u8 = 0xA0;
const HEADER_UPSAMPLING_ON: u8 = 0xC2;
const HEADER_UPSAMPLING_OFF: u8 = 0xC3;
const HEADER_LEAVE_API: u8 = 0x7C;
const HEADER_GRIP: u8 = 0x1D;

/// A frame to the hand (without its address, which is given at encoding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// A 15-byte control frame: six raw values in joint order.
    Control {
        /// Meaning of the values.
        mode: ControlMode,
        /// Reply the hand should send.
        variant: ReplyVariant,
        /// Raw values, joint order (see [`JOINT_NAMES`]).
        values: [i16; NUM_JOINTS],
    },
    /// Read-only request `0xA0..0xA2`: a reply without taking control.
    ReadOnly {
        /// Reply the hand should send.
        variant: ReplyVariant,
    },
    /// `0xC2`: thumb-rotator upsampling on.
    UpsamplingOn,
    /// `0xC3`: thumb-rotator upsampling off.
    UpsamplingOff,
    /// `0x7C`: leave API control now.
    LeaveApi,
    /// `0x1D`: run a built-in grip.
    Grip {
        /// Grip number.
        grip: u8,
        /// Grip speed.
        speed: u8,
    },
}

/// A command together with the address it was sent to, as decoded by a hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AddressedCommand {
    /// Slave address byte of the frame.
    pub address: u8,
    /// The decoded command.
    pub command: Command,
}

impl Command {
    /// A position command from targets in degrees (truncated toward zero,
    /// clamped to ±32767 raw; NaN becomes 0°).
    pub fn position_deg(targets: &[f32; NUM_JOINTS], variant: ReplyVariant) -> Self {
        Command::Control {
            mode: ControlMode::Position,
            variant,
            values: targets.map(position_to_raw),
        }
    }

    /// A velocity command from degrees per second.
    pub fn velocity_deg_s(targets: &[f32; NUM_JOINTS], variant: ReplyVariant) -> Self {
        Command::Control {
            mode: ControlMode::Velocity,
            variant,
            values: targets.map(velocity_to_raw),
        }
    }

    /// A torque (current) command from amperes.
    pub fn torque_amps(targets: &[f32; NUM_JOINTS], variant: ReplyVariant) -> Self {
        Command::Control {
            mode: ControlMode::Torque,
            variant,
            values: targets.map(torque_to_raw),
        }
    }

    /// A duty (voltage) command from percent.
    pub fn duty_percent(targets: &[f32; NUM_JOINTS], variant: ReplyVariant) -> Self {
        Command::Control {
            mode: ControlMode::Duty,
            variant,
            values: targets.map(duty_to_raw),
        }
    }

    /// The header byte of this command.
    pub fn header(&self) -> u8 {
        match *self {
            Command::Control { mode, variant, .. } => mode.base() | variant.nibble(),
            Command::ReadOnly { variant } => HEADER_READ_ONLY | variant.nibble(),
            Command::UpsamplingOn => HEADER_UPSAMPLING_ON,
            Command::UpsamplingOff => HEADER_UPSAMPLING_OFF,
            Command::LeaveApi => HEADER_LEAVE_API,
            Command::Grip { .. } => HEADER_GRIP,
        }
    }

    /// The reply this command asks for, if the hand answers it.
    pub fn reply_variant(&self) -> Option<ReplyVariant> {
        match *self {
            Command::Control { variant, .. } | Command::ReadOnly { variant } => Some(variant),
            _ => None,
        }
    }

    /// Raw frame (address, header, payload, checksum) for `address`.
    pub fn encode_raw(&self, address: u8) -> Vec<u8> {
        let mut raw = Vec::with_capacity(CONTROL_FRAME_LEN);
        raw.push(address);
        raw.push(self.header());
        match *self {
            Command::Control { values, .. } => {
                for v in values {
                    raw.extend_from_slice(&v.to_le_bytes());
                }
            }
            Command::Grip { grip, speed } => {
                raw.push(grip);
                raw.push(speed);
            }
            _ => {}
        }
        raw.push(checksum(&raw));
        raw
    }

    /// Stuffed frame, ready for the wire.
    pub fn encode(&self, address: u8) -> Vec<u8> {
        stuff(&self.encode_raw(address))
    }

    /// Decodes a raw frame sent to the hand (checksum included and checked).
    pub fn decode_raw(raw: &[u8]) -> Result<AddressedCommand, ProtocolError> {
        if raw.len() < 3 {
            return Err(ProtocolError::TooShort(raw.len()));
        }
        verify_checksum(raw)?;
        let (address, header) = (raw[0], raw[1]);
        let expect = |what: &'static str, expected: usize| {
            if raw.len() == expected {
                Ok(())
            } else {
                Err(ProtocolError::WrongLength {
                    what,
                    expected,
                    got: raw.len(),
                })
            }
        };
        let command = match header {
            HEADER_UPSAMPLING_ON => {
                expect("upsampling-on frame", 3)?;
                Command::UpsamplingOn
            }
            HEADER_UPSAMPLING_OFF => {
                expect("upsampling-off frame", 3)?;
                Command::UpsamplingOff
            }
            HEADER_LEAVE_API => {
                expect("leave-API frame", 3)?;
                Command::LeaveApi
            }
            HEADER_GRIP => {
                expect("grip frame", 5)?;
                Command::Grip {
                    grip: raw[2],
                    speed: raw[3],
                }
            }
            h if h & 0xF0 == HEADER_READ_ONLY => {
                let variant =
                    ReplyVariant::from_header(h).ok_or(ProtocolError::UnknownHeader(h))?;
                expect("read-only frame", 3)?;
                Command::ReadOnly { variant }
            }
            h => {
                let mode =
                    ControlMode::from_base(h & 0xF0).ok_or(ProtocolError::UnknownHeader(h))?;
                let variant =
                    ReplyVariant::from_header(h).ok_or(ProtocolError::UnknownHeader(h))?;
                expect("control frame", CONTROL_FRAME_LEN)?;
                let mut values = [0i16; NUM_JOINTS];
                for (v, b) in values.iter_mut().zip(raw[2..14].chunks_exact(2)) {
                    *v = i16::from_le_bytes([b[0], b[1]]);
                }
                Command::Control {
                    mode,
                    variant,
                    values,
                }
            }
        };
        Ok(AddressedCommand { address, command })
    }

    /// For a position command, the targets in degrees.
    pub fn position_targets_deg(&self) -> Option<[f32; NUM_JOINTS]> {
        match *self {
            Command::Control {
                mode: ControlMode::Position,
                values,
                ..
            } => Some(values.map(raw_to_position)),
            _ => None,
        }
    }
}

// ---------------------------------------------------------------------------
// Replies

/// Variant-specific payload of a reply, in raw protocol units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyData {
    /// V1: motor currents and touch data.
    V1 {
        /// Motor currents, raw (`A × 620.606`).
        currents: [i16; NUM_JOINTS],
        /// 30 touch readings, 12 bit.
        touch: [u16; NUM_TOUCH],
    },
    /// V2: rotor velocities and touch data.
    V2 {
        /// Rotor velocities, raw (`rad/s × 4`).
        rotor_velocities: [i16; NUM_JOINTS],
        /// 30 touch readings, 12 bit.
        touch: [u16; NUM_TOUCH],
    },
    /// V3: motor currents and rotor velocities.
    V3 {
        /// Motor currents, raw.
        currents: [i16; NUM_JOINTS],
        /// Rotor velocities, raw.
        rotor_velocities: [i16; NUM_JOINTS],
    },
}

/// A decoded reply from the hand, in raw units with accessors for physical
/// units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reply {
    /// Header byte (echoes the command's header; its low nibble must agree
    /// with [`Reply::data`]'s variant).
    pub header: u8,
    /// Joint positions, raw (`deg × 32767 / 150`).
    pub positions: [i16; NUM_JOINTS],
    /// Variant-specific data.
    pub data: ReplyData,
    /// Status byte: bit `j` set = a safety limit overrides motor `j`.
    pub status: u8,
}

fn read_i16(b: &[u8], at: usize) -> i16 {
    i16::from_le_bytes([b[at], b[at + 1]])
}

impl Reply {
    /// Decodes a raw reply (checksum included and checked). The variant is
    /// taken from the header's low nibble and must match the length.
    pub fn decode_raw(raw: &[u8]) -> Result<Reply, ProtocolError> {
        if raw.len() < 2 {
            return Err(ProtocolError::TooShort(raw.len()));
        }
        verify_checksum(raw)?;
        let header = raw[0];
        let variant =
            ReplyVariant::from_header(header).ok_or(ProtocolError::UnknownVariant(header))?;
        if raw.len() != variant.reply_len() {
            return Err(ProtocolError::WrongLength {
                what: "reply",
                expected: variant.reply_len(),
                got: raw.len(),
            });
        }
        let mut positions = [0i16; NUM_JOINTS];
        let mut second = [0i16; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            positions[j] = read_i16(raw, 1 + 4 * j);
            second[j] = read_i16(raw, 3 + 4 * j);
        }
        let (data, status) = match variant {
            ReplyVariant::V1 | ReplyVariant::V2 => {
                let mut packed = [0u8; TOUCH_BYTES];
                packed.copy_from_slice(&raw[25..25 + TOUCH_BYTES]);
                let touch = unpack_touch(&packed);
                let data = if variant == ReplyVariant::V1 {
                    ReplyData::V1 {
                        currents: second,
                        touch,
                    }
                } else {
                    ReplyData::V2 {
                        rotor_velocities: second,
                        touch,
                    }
                };
                (data, raw[70])
            }
            ReplyVariant::V3 => {
                let mut rotor_velocities = [0i16; NUM_JOINTS];
                for (j, v) in rotor_velocities.iter_mut().enumerate() {
                    *v = read_i16(raw, 25 + 2 * j);
                }
                (
                    ReplyData::V3 {
                        currents: second,
                        rotor_velocities,
                    },
                    raw[37],
                )
            }
        };
        Ok(Reply {
            header,
            positions,
            data,
            status,
        })
    }

    /// The variant of [`Reply::data`].
    pub fn variant(&self) -> ReplyVariant {
        match self.data {
            ReplyData::V1 { .. } => ReplyVariant::V1,
            ReplyData::V2 { .. } => ReplyVariant::V2,
            ReplyData::V3 { .. } => ReplyVariant::V3,
        }
    }

    /// Raw frame (checksum included). The header's low nibble is forced to
    /// the data's variant so the frame is always self-consistent.
    pub fn encode_raw(&self) -> Vec<u8> {
        let variant = self.variant();
        let mut raw = Vec::with_capacity(variant.reply_len());
        raw.push((self.header & 0xF0) | variant.nibble());
        let second = match self.data {
            ReplyData::V1 { currents, .. } | ReplyData::V3 { currents, .. } => currents,
            ReplyData::V2 {
                rotor_velocities, ..
            } => rotor_velocities,
        };
        for (p, x) in self.positions.iter().zip(&second) {
            raw.extend_from_slice(&p.to_le_bytes());
            raw.extend_from_slice(&x.to_le_bytes());
        }
        match self.data {
            ReplyData::V1 { touch, .. } | ReplyData::V2 { touch, .. } => {
                raw.extend_from_slice(&pack_touch(&touch));
            }
            ReplyData::V3 {
                rotor_velocities, ..
            } => {
                for v in rotor_velocities {
                    raw.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
        raw.push(self.status);
        raw.push(checksum(&raw));
        raw
    }

    /// Stuffed frame, ready for the wire.
    pub fn encode(&self) -> Vec<u8> {
        stuff(&self.encode_raw())
    }

    /// Joint positions in degrees.
    pub fn positions_deg(&self) -> [f32; NUM_JOINTS] {
        self.positions.map(raw_to_position)
    }

    /// Motor currents in amperes (V1, V3).
    pub fn currents_a(&self) -> Option<[f32; NUM_JOINTS]> {
        match self.data {
            ReplyData::V1 { currents, .. } | ReplyData::V3 { currents, .. } => {
                Some(currents.map(raw_to_current))
            }
            ReplyData::V2 { .. } => None,
        }
    }

    /// Rotor velocities in rad/s (V2, V3).
    pub fn rotor_velocities_rad_s(&self) -> Option<[f32; NUM_JOINTS]> {
        match self.data {
            ReplyData::V2 {
                rotor_velocities, ..
            }
            | ReplyData::V3 {
                rotor_velocities, ..
            } => Some(rotor_velocities.map(raw_to_rotor_velocity)),
            ReplyData::V1 { .. } => None,
        }
    }

    /// Joint velocities in rad/s, from the rotor velocities and gear ratios
    /// (V2, V3).
    pub fn joint_velocities_rad_s(&self) -> Option<[f32; NUM_JOINTS]> {
        let rotor = self.rotor_velocities_rad_s()?;
        let mut out = [0f32; NUM_JOINTS];
        for (j, v) in out.iter_mut().enumerate() {
            *v = rotor_to_joint_velocity(j, rotor[j]);
        }
        Some(out)
    }

    /// The 30 raw 12-bit touch readings (V1, V2).
    pub fn touch_raw(&self) -> Option<&[u16; NUM_TOUCH]> {
        match &self.data {
            ReplyData::V1 { touch, .. } | ReplyData::V2 { touch, .. } => Some(touch),
            ReplyData::V3 { .. } => None,
        }
    }

    /// The 30 touch readings converted to newtons (V1, V2).
    pub fn touch_newtons(&self) -> Option<[f32; NUM_TOUCH]> {
        self.touch_raw().map(|t| t.map(touch_to_newtons))
    }

    /// Whether a safety limit overrides motor `joint` (status bit `joint`).
    pub fn joint_overridden(&self, joint: usize) -> bool {
        joint < NUM_JOINTS && self.status & (1 << joint) != 0
    }
}

// ---------------------------------------------------------------------------
// Streaming decoder

/// Counters kept by a [`FrameDecoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames accepted (checksum valid, long enough).
    pub frames: u64,
    /// Frames rejected because their checksum was wrong.
    pub bad_checksum: u64,
    /// Frames of `min_len - 1` bytes or fewer that were skipped.
    pub short_skipped: u64,
    /// Frames dropped for an invalid escape sequence.
    pub bad_escape: u64,
    /// Frames dropped for exceeding the maximum length.
    pub oversize: u64,
    /// Bytes seen outside any frame (before the first delimiter).
    pub garbage_bytes: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DecodeState {
    /// Waiting for the first delimiter.
    Idle,
    /// Inside a frame.
    InFrame,
    /// Inside a frame, the previous byte was `0x7D`.
    Escape,
}

/// Streaming decoder: feed it arbitrary chunks of wire bytes, get back every
/// raw frame whose checksum is valid.
///
/// `0x7E` is the only synchronisation point: every delimiter ends the frame
/// in progress and starts a new one, so after garbage, a truncated frame or
/// stray bytes the decoder is back in step at the next delimiter. Frames
/// shorter than the minimum length (adapters emit stray `00`s), with invalid
/// escapes, longer than the maximum or with a bad checksum are dropped and
/// counted in [`DecoderStats`].
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    state: DecodeState,
    corrupt: bool,
    min_len: usize,
    max_len: usize,
    stats: DecoderStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// Longest raw frame accepted by default (the longest reply is 72).
    pub const DEFAULT_MAX_LEN: usize = 128;

    /// A decoder for replies from the hand: frames of 3 bytes or fewer are
    /// skipped, as the spec asks of receivers.
    pub fn new() -> Self {
        Self::with_limits(4, Self::DEFAULT_MAX_LEN)
    }

    /// A decoder for frames sent to the hand, whose read-only and misc
    /// frames are 3 bytes long: only frames of 2 bytes or fewer are skipped.
    pub fn for_commands() -> Self {
        Self::with_limits(3, Self::DEFAULT_MAX_LEN)
    }

    /// A decoder accepting raw frames of `min_len..=max_len` bytes.
    pub fn with_limits(min_len: usize, max_len: usize) -> Self {
        FrameDecoder {
            buf: Vec::with_capacity(max_len),
            state: DecodeState::Idle,
            corrupt: false,
            min_len: min_len.max(1),
            max_len: max_len.max(1),
            stats: DecoderStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Forgets any partial frame and waits for the next delimiter.
    pub fn reset(&mut self) {
        self.buf.clear();
        self.state = DecodeState::Idle;
        self.corrupt = false;
    }

    /// Feeds bytes, appending each complete valid raw frame to `out`.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Vec<u8>>) {
        for &b in bytes {
            if b == FRAME_DELIMITER {
                if self.state == DecodeState::Escape && !self.corrupt {
                    self.stats.bad_escape += 1;
                    self.corrupt = true;
                }
                if self.state != DecodeState::Idle {
                    self.finish(out);
                }
                self.buf.clear();
                self.corrupt = false;
                self.state = DecodeState::InFrame;
                continue;
            }
            match self.state {
                DecodeState::Idle => self.stats.garbage_bytes += 1,
                DecodeState::InFrame => {
                    if b == ESCAPE {
                        self.state = DecodeState::Escape;
                    } else {
                        self.push_byte(b);
                    }
                }
                DecodeState::Escape => {
                    self.state = DecodeState::InFrame;
                    let v = b ^ ESCAPE_XOR;
                    if v != FRAME_DELIMITER && v != ESCAPE {
                        if !self.corrupt {
                            self.stats.bad_escape += 1;
                            self.corrupt = true;
                        }
                    } else {
                        self.push_byte(v);
                    }
                }
            }
        }
    }

    /// Feeds bytes and returns the complete valid raw frames they finished.
    pub fn feed(&mut self, bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        self.push(bytes, &mut out);
        out
    }

    fn push_byte(&mut self, b: u8) {
        if self.corrupt {
            return;
        }
        if self.buf.len() >= self.max_len {
            self.stats.oversize += 1;
            self.corrupt = true;
            self.buf.clear();
            return;
        }
        self.buf.push(b);
    }

    fn finish(&mut self, out: &mut Vec<Vec<u8>>) {
        if self.corrupt || self.buf.is_empty() {
            return;
        }
        if self.buf.len() < self.min_len {
            self.stats.short_skipped += 1;
        } else if checksum_ok(&self.buf) {
            self.stats.frames += 1;
            out.push(std::mem::take(&mut self.buf));
        } else {
            self.stats.bad_checksum += 1;
        }
    }
}

#[cfg(test)]
mod tests;
