//! UDP sources: `--teleop udp:HOST:PORT` (joint targets) and
//! `--override udp:HOST:PORT` (mode names).
//!
//! # Datagrams
//!
//! - **Targets** (`--teleop`): exactly 24 bytes, six IEEE-754 `f32` in
//!   little-endian byte order, the joint targets in degrees in protocol
//!   order: index, middle, ring, pinky, thumb flexor, thumb rotator
//!   (Python: `struct.pack("<6f", *targets)`). Any other length, or a NaN
//!   or infinity, is malformed: counted and ignored. Values outside the
//!   joint ranges are not malformed; the safety clamps limit them like
//!   any command.
//! - **Modes** (`--override`): the ASCII name of the mode, `auto`, `open`,
//!   `close` or `hold` (case-insensitive, surrounding white space such as
//!   a newline ignored; at most 16 bytes). Anything else is malformed.
//!
//! The socket is bound to `HOST:PORT` (e.g. `127.0.0.1:9870`, or
//! `0.0.0.0:9870` for a sender on another machine) and read on a thread of
//! its own; the newest datagram wins.

use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use super::{ControlMode, Latest, ModeSource, SourceCounts, TargetSource, TeleopError};
use crate::protocol::NUM_JOINTS;

/// Bytes of a target datagram.
pub const TARGET_DATAGRAM_LEN: usize = 4 * NUM_JOINTS;
/// Longest mode datagram.
pub const MAX_MODE_DATAGRAM_LEN: usize = 16;
/// How often the receiving thread checks that it should stop.
const POLL: Duration = Duration::from_millis(50);

/// Whether `addr` is `HOST:PORT` with a port (resolution happens at bind).
pub fn valid_addr(addr: &str) -> bool {
    match addr.rsplit_once(':') {
        Some((host, port)) => !host.is_empty() && port.parse::<u16>().is_ok(),
        None => false,
    }
}

/// A target datagram's six values, or `None` when it is malformed.
pub fn parse_targets(datagram: &[u8]) -> Option<[f32; NUM_JOINTS]> {
    if datagram.len() != TARGET_DATAGRAM_LEN {
        return None;
    }
    let mut out = [0f32; NUM_JOINTS];
    for (v, b) in out.iter_mut().zip(datagram.chunks_exact(4)) {
        *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// A mode datagram's mode, or `None` when it is malformed.
pub fn parse_mode(datagram: &[u8]) -> Option<ControlMode> {
    if datagram.len() > MAX_MODE_DATAGRAM_LEN {
        return None;
    }
    ControlMode::parse(std::str::from_utf8(datagram).ok()?)
}

/// A socket read on its own thread into a [`Latest`] cell.
struct Receiver<T> {
    latest: Latest<T>,
    counts: SourceCounts,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    local: SocketAddr,
}

impl<T: Copy + Send + 'static> Receiver<T> {
    fn spawn(addr: &str, parse: fn(&[u8]) -> Option<T>) -> Result<Self, TeleopError> {
        let bind_err = |source| TeleopError::Bind {
            addr: addr.into(),
            source,
        };
        let resolved: Vec<SocketAddr> = addr.to_socket_addrs().map_err(bind_err)?.collect();
        let socket = UdpSocket::bind(&resolved[..]).map_err(bind_err)?;
        socket.set_read_timeout(Some(POLL)).map_err(bind_err)?;
        let local = socket.local_addr().map_err(bind_err)?;
        let latest = Latest::new();
        let counts = SourceCounts::default();
        let stop = Arc::new(AtomicBool::new(false));
        let (cell, c, halt) = (latest.clone(), counts.clone(), Arc::clone(&stop));
        let thread = std::thread::Builder::new()
            .name("udp-source".into())
            .spawn(move || {
                // One byte more than the longest valid datagram, so a longer
                // one shows as too long rather than truncated to fit.
                let mut buf = [0u8; 64];
                while !halt.load(Ordering::Relaxed) {
                    match socket.recv_from(&mut buf) {
                        Ok((n, _)) => match parse(&buf[..n.min(buf.len())]) {
                            Some(v) if n < buf.len() => {
                                cell.set(v);
                                c.accept();
                            }
                            _ => {
                                c.reject();
                                tracing::debug!(bytes = n, "malformed datagram ignored");
                            }
                        },
                        Err(e)
                            if matches!(
                                e.kind(),
                                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                            ) => {}
                        Err(e) => {
                            tracing::debug!("udp receive: {e}");
                            std::thread::sleep(POLL);
                        }
                    }
                }
            })
            .map_err(|e| TeleopError::Thread("udp", e))?;
        tracing::info!("listening for datagrams on udp {local}");
        Ok(Receiver {
            latest,
            counts,
            stop,
            thread: Some(thread),
            local,
        })
    }
}

impl<T> Drop for Receiver<T> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// `--teleop udp:HOST:PORT`: the newest valid target datagram.
pub struct UdpTargets {
    rx: Receiver<[f32; NUM_JOINTS]>,
    last: Option<[f32; NUM_JOINTS]>,
}

impl UdpTargets {
    /// Binds `addr` (`HOST:PORT`) and starts reading.
    pub fn bind(addr: &str) -> Result<Self, TeleopError> {
        Ok(UdpTargets {
            rx: Receiver::spawn(addr, parse_targets)?,
            last: None,
        })
    }

    /// The bound address (the port chosen for `:0`).
    pub fn local_addr(&self) -> SocketAddr {
        self.rx.local
    }
}

impl TargetSource for UdpTargets {
    fn target(&mut self, _step: u64) -> Option<[f32; NUM_JOINTS]> {
        if let Some(v) = self.rx.latest.poll() {
            self.last = Some(v);
        }
        self.last
    }

    fn counts(&self) -> SourceCounts {
        self.rx.counts.clone()
    }
}

/// `--override udp:HOST:PORT`: modes named by datagrams.
pub struct UdpModes {
    rx: Receiver<ControlMode>,
}

impl UdpModes {
    /// Binds `addr` (`HOST:PORT`) and starts reading.
    pub fn bind(addr: &str) -> Result<Self, TeleopError> {
        Ok(UdpModes {
            rx: Receiver::spawn(addr, parse_mode)?,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.rx.local
    }
}

impl ModeSource for UdpModes {
    fn poll(&mut self) -> Option<ControlMode> {
        self.rx.latest.poll()
    }

    fn counts(&self) -> SourceCounts {
        self.rx.counts.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    fn wait_for<T>(mut f: impl FnMut() -> Option<T>) -> Option<T> {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(3) {
            if let Some(v) = f() {
                return Some(v);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    fn pack(v: [f32; 6]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn target_datagrams_malformed_ones_ignored_silence_keeps_the_last() {
        let mut src = UdpTargets::bind("127.0.0.1:0").unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = src.local_addr();
        let good = [10.0, 20.0, 30.0, 40.0, 50.0, -60.0];
        tx.send_to(&pack(good), to).unwrap();
        assert_eq!(wait_for(|| src.target(0)), Some(good));
        let counts = src.counts();
        let mut nan = pack(good);
        nan[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
        for bad in [
            vec![1u8; 23],
            vec![1u8; 25],
            vec![],
            nan,
            b"10,20,30,40,50,60".to_vec(),
        ] {
            tx.send_to(&bad, to).unwrap();
        }
        assert!(wait_for(|| (counts.malformed() >= 5).then_some(())).is_some());
        assert_eq!(
            src.target(1),
            Some(good),
            "malformed never commanded; silence keeps the last"
        );
        assert_eq!(counts.accepted(), 1);
    }

    #[test]
    fn mode_datagrams() {
        let mut src = UdpModes::bind("127.0.0.1:0").unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        tx.send_to(b"close\n", src.local_addr()).unwrap();
        assert_eq!(wait_for(|| src.poll()), Some(ControlMode::Close));
        tx.send_to(b"closer", src.local_addr()).unwrap();
        tx.send_to(&[0xff; 3], src.local_addr()).unwrap();
        let c = src.counts();
        assert!(wait_for(|| (c.malformed() >= 2).then_some(())).is_some());
        assert_eq!(src.poll(), None);
        assert!(parse_mode(&[b'a'; 17]).is_none());
    }

    #[test]
    fn bind_errors_are_typed() {
        let taken = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = taken.local_addr().unwrap().to_string();
        assert!(matches!(
            UdpTargets::bind(&addr),
            Err(TeleopError::Bind { .. })
        ));
        assert!(valid_addr("localhost:9870"));
        assert!(!valid_addr(":9870"));
    }
}
