//! Serial transport to the hand: the [`HandLink`] abstraction and its
//! [`SerialLink`] implementation over the `serialport` crate (a real UART
//! adapter or the simulator's pseudo-terminal, which opens the same way).
//!
//! A link tracks when it last decoded a valid reply, so the control loop can
//! tell a healthy link ([`LinkState::Up`]), an open port that has stopped
//! answering ([`LinkState::Silent`]) and a port that failed or was closed
//! ([`LinkState::Disconnected`]); [`HandLink::reconnect`] reopens it.

use std::collections::VecDeque;
use std::fmt;
use std::io::{ErrorKind, Write};
use std::os::fd::{AsRawFd, RawFd};
use std::sync::{Arc, Mutex, TryLockError};
use std::time::{Duration, Instant};

use serialport::{DataBits, FlowControl, Parity, SerialPort, StopBits, TTYPort};
use thiserror::Error;
use tracing::{debug, warn};

use crate::control::guard::EmergencyOpen;
use crate::protocol::{
    Command, DEFAULT_ADDRESS, DecoderStats, FrameDecoder, OPEN_POSITION_DEG, Reply, ReplyVariant,
};

/// Default baud rate of the hand's UART.
pub const DEFAULT_BAUD: u32 = 460_800;

/// Parses a slave address written in decimal (`80`) or hex (`0x50`).
pub fn parse_address(s: &str) -> Result<u8, String> {
    let parsed = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(hex) => u8::from_str_radix(hex, 16),
        None => s.parse(),
    };
    parsed.map_err(|e| format!("`{s}` is not a byte address: {e}"))
}

/// Errors from a [`HandLink`].
#[derive(Debug, Error)]
pub enum LinkError {
    /// The port could not be opened.
    #[error("cannot open serial port {path}")]
    Open {
        /// Port path.
        path: String,
        /// Underlying error.
        #[source]
        source: serialport::Error,
    },
    /// A read or write failed; the port has been closed.
    #[error("serial I/O on {path} failed")]
    Io {
        /// Port path.
        path: String,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The port's output queue is full: the frame was not sent (the link
    /// stays open).
    #[error("serial port {0}: output queue full, frame not sent")]
    Busy(String),
    /// The link has no open port (after an I/O error); call
    /// [`HandLink::reconnect`].
    #[error("serial port {0} is not open")]
    NotConnected(String),
}

/// Health of a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LinkState {
    /// A valid reply arrived within the lost-link window.
    Up,
    /// The port is open but no valid reply arrived within the window.
    Silent,
    /// The port is closed (an I/O error, or never opened).
    Disconnected,
}

impl fmt::Display for LinkState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LinkState::Up => "up",
            LinkState::Silent => "silent",
            LinkState::Disconnected => "disconnected",
        })
    }
}

/// Counters kept by a link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Frames written.
    pub frames_sent: u64,
    /// Bytes written.
    pub bytes_sent: u64,
    /// Bytes read.
    pub bytes_received: u64,
    /// Valid replies decoded.
    pub replies: u64,
    /// Checksum-valid frames that were not a well-formed reply.
    pub malformed_replies: u64,
    /// Successful (re)opens of the port, the first one included.
    pub opens: u64,
    /// Failed open attempts.
    pub failed_opens: u64,
    /// I/O errors (each one closes the port).
    pub io_errors: u64,
    /// Frame decoder counters, accumulated over every connection.
    pub decoder: DecoderStats,
}

/// A connection to a hand that sends commands and yields decoded replies.
pub trait HandLink: Send {
    /// Sends one command.
    fn send(&mut self, command: &Command) -> Result<(), LinkError>;

    /// Waits up to `timeout` for the next valid reply; `Ok(None)` when none
    /// arrived in time. A zero timeout only drains what is already there.
    fn recv(&mut self, timeout: Duration) -> Result<Option<Reply>, LinkError>;

    /// Closes and reopens the connection.
    fn reconnect(&mut self) -> Result<(), LinkError>;

    /// Current health, judged at `now`.
    fn state(&self, now: Instant) -> LinkState;

    /// Counters so far.
    fn stats(&self) -> LinkStats;

    /// Human-readable name of the endpoint (the port path).
    fn name(&self) -> String;

    /// An independent way to command the hand open from any thread (for
    /// the [`crate::control::guard::OpenGuard`] and panic hooks); `None`
    /// when the link has none.
    fn emergency_open(&self) -> Option<Arc<dyn EmergencyOpen>> {
        None
    }

    /// The open port's descriptor and the encoded open command, for the
    /// dead-man watchdog process ([`crate::control::watchdog::Watchdog`]);
    /// `None` when no port is open or the link is not a file descriptor.
    fn watchdog_line(&self) -> Option<(RawFd, Vec<u8>)> {
        None
    }
}

/// The emergency line of a [`SerialLink`]: a duplicate of the open port's
/// descriptor (renewed on every reconnect) and the encoded open command.
struct SerialEmergency {
    frame: Vec<u8>,
    port: Mutex<Option<Box<dyn SerialPort>>>,
}

impl EmergencyOpen for SerialEmergency {
    fn open_now(&self) -> bool {
        // Never wait long: the caller may be a panic hook on a thread that
        // was replacing the port.
        let t0 = Instant::now();
        let mut guard = loop {
            match self.port.try_lock() {
                Ok(g) => break g,
                Err(TryLockError::Poisoned(p)) => break p.into_inner(),
                Err(TryLockError::WouldBlock) if t0.elapsed() < Duration::from_millis(20) => {
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(TryLockError::WouldBlock) => return false,
            }
        };
        match guard.as_mut() {
            Some(port) => port
                .write_all(&self.frame)
                .and_then(|()| port.flush())
                .is_ok(),
            None => false,
        }
    }
}

/// Settings of a [`SerialLink`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialConfig {
    /// Port path (`/dev/ttyUSB0`, or the simulator's pty).
    pub path: String,
    /// Baud rate; 8N1 without flow control is always used.
    pub baud: u32,
    /// Slave address of the hand.
    pub address: u8,
    /// Longest single blocking read.
    pub read_timeout: Duration,
    /// The link counts as [`LinkState::Silent`] once no valid reply has
    /// arrived for this long.
    pub lost_after: Duration,
}

impl SerialConfig {
    /// Defaults (460800 baud, address 0x50, 5 ms reads, 250 ms lost-link
    /// window) for `path`.
    pub fn new(path: impl Into<String>) -> Self {
        SerialConfig {
            path: path.into(),
            baud: DEFAULT_BAUD,
            address: DEFAULT_ADDRESS,
            read_timeout: Duration::from_millis(5),
            lost_after: Duration::from_millis(250),
        }
    }
}

/// A [`HandLink`] over a serial port.
pub struct SerialLink {
    config: SerialConfig,
    port: Option<TTYPort>,
    decoder: FrameDecoder,
    decoder_base: DecoderStats,
    pending: VecDeque<Reply>,
    frames: Vec<Vec<u8>>,
    /// Reference for the lost-link window: last valid reply, or the open.
    last_heard: Instant,
    stats: LinkStats,
    wire: Vec<u8>,
    emergency: Arc<SerialEmergency>,
}

impl fmt::Debug for SerialLink {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SerialLink")
            .field("config", &self.config)
            .field("open", &self.port.is_some())
            .field("stats", &self.stats)
            .finish()
    }
}

fn add_stats(a: DecoderStats, b: DecoderStats) -> DecoderStats {
    DecoderStats {
        frames: a.frames + b.frames,
        bad_checksum: a.bad_checksum + b.bad_checksum,
        short_skipped: a.short_skipped + b.short_skipped,
        bad_escape: a.bad_escape + b.bad_escape,
        oversize: a.oversize + b.oversize,
        garbage_bytes: a.garbage_bytes + b.garbage_bytes,
    }
}

impl SerialLink {
    /// Opens the port described by `config`.
    pub fn open(config: SerialConfig) -> Result<Self, LinkError> {
        let mut link = SerialLink {
            port: None,
            decoder: FrameDecoder::new(),
            decoder_base: DecoderStats::default(),
            pending: VecDeque::new(),
            frames: Vec::new(),
            last_heard: Instant::now(),
            stats: LinkStats::default(),
            wire: Vec::with_capacity(64),
            emergency: Arc::new(SerialEmergency {
                frame: Command::position_deg(&OPEN_POSITION_DEG, ReplyVariant::V1)
                    .encode(config.address),
                port: Mutex::new(None),
            }),
            config,
        };
        link.open_port()?;
        Ok(link)
    }

    /// The settings this link was opened with.
    pub fn config(&self) -> &SerialConfig {
        &self.config
    }

    fn open_port(&mut self) -> Result<(), LinkError> {
        self.close();
        let result = serialport::new(&self.config.path, self.config.baud)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(self.config.read_timeout)
            .open_native();
        match result {
            Ok(port) => {
                // Whatever was queued before belongs to a previous session.
                let _ = port.clear(serialport::ClearBuffer::All);
                // Non-blocking: the tick's reads and writes never wait in
                // the kernel (see `read_once` and `send`).
                // SAFETY: F_GETFL/F_SETFL on the descriptor just opened.
                unsafe {
                    let fd = port.as_raw_fd();
                    let flags = libc::fcntl(fd, libc::F_GETFL);
                    if flags >= 0 {
                        libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK);
                    }
                }
                debug!(path = %self.config.path, baud = self.config.baud, "serial port open");
                let dup = port.try_clone().ok();
                *self
                    .emergency
                    .port
                    .lock()
                    .unwrap_or_else(|p| p.into_inner()) = dup;
                self.port = Some(port);
                self.last_heard = Instant::now();
                self.stats.opens += 1;
                Ok(())
            }
            Err(source) => {
                self.stats.failed_opens += 1;
                Err(LinkError::Open {
                    path: self.config.path.clone(),
                    source,
                })
            }
        }
    }

    fn close(&mut self) {
        // The duplicate goes too: the port is opened exclusively, and a
        // reopen would fail while any descriptor of it is still open.
        *self
            .emergency
            .port
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = None;
        self.port = None;
        self.decoder_base = add_stats(self.decoder_base, self.decoder.stats());
        self.decoder = FrameDecoder::new();
        self.pending.clear();
    }

    fn io_error(&mut self, source: std::io::Error) -> LinkError {
        warn!(path = %self.config.path, error = %source, "serial I/O error, closing port");
        self.stats.io_errors += 1;
        self.close();
        LinkError::Io {
            path: self.config.path.clone(),
            source,
        }
    }

    /// One read of at most `timeout`; decodes whatever arrived.
    ///
    /// It waits by asking the driver how many bytes are queued (`TIOCINQ`)
    /// every [`INQ_POLL`], not with `poll()` or a blocking `read()`: on a
    /// tty both wait, when nothing is queued yet, for the kernel worker
    /// that moves received bytes into the line discipline, and that worker
    /// runs at normal priority. A real-time tick would then wait on
    /// whatever starves it (measured on a pty beside busy loops: the tick
    /// in `n_tty_poll → __flush_work` for up to 240 ms). A reply the worker
    /// has not delivered in time is simply not there yet.
    fn read_once(&mut self, timeout: Duration) -> Result<(), LinkError> {
        let deadline = Instant::now() + timeout;
        let queued = loop {
            let Some(port) = self.port.as_mut() else {
                return Err(LinkError::NotConnected(self.config.path.clone()));
            };
            match port.bytes_to_read() {
                Ok(0) => {}
                Ok(n) => break n as usize,
                Err(e) => return Err(self.io_error(std::io::Error::other(e))),
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(());
            }
            std::thread::sleep((deadline - now).min(INQ_POLL));
        };
        let Some(port) = self.port.as_mut() else {
            return Err(LinkError::NotConnected(self.config.path.clone()));
        };
        let mut buf = [0u8; 512];
        let want = queued.min(buf.len());
        // A plain read(2) of bytes already queued: the port's own read
        // would poll() first, which can wait for the worker (above).
        // SAFETY: reads at most `want` bytes into `buf`, on the open port.
        let got = unsafe { libc::read(port.as_raw_fd(), buf.as_mut_ptr().cast(), want) };
        let result = if got < 0 {
            Err(std::io::Error::last_os_error())
        } else {
            Ok(got as usize)
        };
        match result {
            Ok(0) => Ok(()),
            Ok(n) => {
                self.stats.bytes_received += n as u64;
                self.frames.clear();
                self.decoder.push(&buf[..n], &mut self.frames);
                for raw in self.frames.drain(..) {
                    match Reply::decode_raw(&raw) {
                        Ok(reply) => {
                            self.stats.replies += 1;
                            self.last_heard = Instant::now();
                            self.pending.push_back(reply);
                        }
                        Err(e) => {
                            self.stats.malformed_replies += 1;
                            debug!(error = %e, "dropping malformed reply");
                        }
                    }
                }
                Ok(())
            }
            Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => Ok(()),
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(()),
            Err(e) => Err(self.io_error(e)),
        }
    }
}

/// How often [`SerialLink`] asks the driver for queued bytes while it
/// waits for a reply.
const INQ_POLL: Duration = Duration::from_micros(500);

impl HandLink for SerialLink {
    fn send(&mut self, command: &Command) -> Result<(), LinkError> {
        self.wire.clear();
        crate::protocol::stuff_into(&command.encode_raw(self.config.address), &mut self.wire);
        let Some(port) = self.port.as_mut() else {
            return Err(LinkError::NotConnected(self.config.path.clone()));
        };
        // No flush: on a tty it is tcdrain(), which waits until the other
        // end has taken the bytes. On a pty that is a kernel worker at
        // normal priority, so a real-time tick would wait on whatever
        // starves that worker (measured: 161 ms beside busy loops). The
        // bytes are queued to the driver either way.
        // A plain non-blocking write(2) too: the port's own write polls
        // first, and a tty's poll can wait for the same worker. A full
        // output queue drops the frame (counted by the caller as not sent);
        // the hand resynchronises on the next frame's delimiter.
        let fd = port.as_raw_fd();
        let mut done = 0;
        while done < self.wire.len() {
            let rest = &self.wire[done..];
            // SAFETY: writes `rest`, a live buffer, to the open port.
            let n = unsafe { libc::write(fd, rest.as_ptr().cast(), rest.len()) };
            if n > 0 {
                done += n as usize;
                continue;
            }
            let e = std::io::Error::last_os_error();
            match e.kind() {
                ErrorKind::Interrupted => continue,
                ErrorKind::WouldBlock => {
                    return Err(LinkError::Busy(self.config.path.clone()));
                }
                _ => return Err(self.io_error(e)),
            }
        }
        self.stats.frames_sent += 1;
        self.stats.bytes_sent += self.wire.len() as u64;
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Reply>, LinkError> {
        if let Some(r) = self.pending.pop_front() {
            return Ok(Some(r));
        }
        let deadline = Instant::now() + timeout;
        loop {
            let now = Instant::now();
            let remaining = deadline.saturating_duration_since(now);
            // A zero timeout still polls once (serialport treats 0 as "now").
            self.read_once(remaining.min(self.config.read_timeout))?;
            if let Some(r) = self.pending.pop_front() {
                return Ok(Some(r));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    fn reconnect(&mut self) -> Result<(), LinkError> {
        self.open_port()
    }

    fn state(&self, now: Instant) -> LinkState {
        if self.port.is_none() {
            LinkState::Disconnected
        } else if now.saturating_duration_since(self.last_heard) <= self.config.lost_after {
            LinkState::Up
        } else {
            LinkState::Silent
        }
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            decoder: add_stats(self.decoder_base, self.decoder.stats()),
            ..self.stats
        }
    }

    fn name(&self) -> String {
        self.config.path.clone()
    }

    fn emergency_open(&self) -> Option<Arc<dyn EmergencyOpen>> {
        Some(Arc::clone(&self.emergency) as Arc<dyn EmergencyOpen>)
    }

    fn watchdog_line(&self) -> Option<(RawFd, Vec<u8>)> {
        let port = self.port.as_ref()?;
        Some((port.as_raw_fd(), self.emergency.frame.clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses() {
        assert_eq!(parse_address("0x50"), Ok(0x50));
        assert_eq!(parse_address("80"), Ok(80));
        assert!(parse_address("0x150").is_err());
        assert!(parse_address("hand").is_err());
    }

    #[test]
    fn open_failure_is_typed() {
        let err = SerialLink::open(SerialConfig::new("/nonexistent/tty")).unwrap_err();
        assert!(matches!(err, LinkError::Open { .. }), "{err}");
        assert!(err.to_string().contains("/nonexistent/tty"));
    }
}
