//! The dead-man watchdog: a small process outside the controller that
//! commands the hand open when the controller dies or freezes.
//!
//! When its controller dies the Ability Hand holds its last position: only
//! something outside the controller can open it. [`Watchdog::spawn`] forks
//! a child process early (before the model is loaded, so the child's copy
//! of the address space is small). The child only ever makes plain system
//! calls on memory it already has: it allocates nothing, takes no lock and
//! runs no destructor. It talks to the controller over a Unix
//! `SOCK_SEQPACKET` socket pair:
//!
//! - [`Watchdog::attach`] passes it a duplicate of the serial port's
//!   descriptor (`SCM_RIGHTS`) and the encoded open command;
//!   [`Watchdog::detach`] makes it close that descriptor (the port is opened
//!   exclusively, so a reconnect needs every copy closed) and waits for its
//!   acknowledgement;
//! - [`Watchdog::arm`] starts the heartbeat check; every control tick calls
//!   [`Watchdog::beat`]; [`Watchdog::pause`] and [`Watchdog::resume`]
//!   bracket a deliberate stop (Ctrl-Z after the hand was opened);
//! - [`Watchdog::end`] ends it quietly after a clean end of the run.
//!
//! The child **acts** when the socket closes without a disarm (the
//! controller died in any way: a signal, SIGKILL, an abort, the OOM killer;
//! the kernel closes the controller's end) or, while armed, when no
//! heartbeat came for [`WatchdogConfig::heartbeat_timeout`] (the controller
//! is frozen, stopped or starved). It then closes its end of the socket (so
//! a controller that wakes up sees that it fired, [`WatchdogError::Fired`]),
//! writes the open command every [`WatchdogConfig::repeat_every`] for
//! [`WatchdogConfig::open_for`] (longer than the hand's 300 ms keep-alive),
//! prints one line on stderr, and exits. It never writes to the port while
//! the controller is alive and beating.
//!
//! The child leaves the terminal's process group and ignores the signals a
//! terminal or a supervisor sends to the group (Ctrl-C, Ctrl-Z, hangup), so
//! it outlives the controller it watches; it runs under `SCHED_FIFO` above
//! the control tick where the host allows it (else at a raised nice level),
//! and asks the OOM killer to spare it.
//!
//! Not covered: power loss and a kernel crash (nothing runs), and a
//! SIGKILL of the watchdog itself together with the controller.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use thiserror::Error;

/// Default heartbeat bound: a controller silent for this long is treated as
/// frozen. Five periods at 30 Hz; with the child's reaction and the write
/// the hand gets the open command well within its 300 ms keep-alive.
pub const DEFAULT_HEARTBEAT_TIMEOUT: Duration = Duration::from_millis(150);
/// Default time the watchdog repeats the open command once it acts.
pub const DEFAULT_OPEN_FOR: Duration = Duration::from_millis(400);
/// Default interval between the open commands it writes.
pub const DEFAULT_REPEAT_EVERY: Duration = Duration::from_millis(20);
/// Longest encoded open command the child keeps (an Ability Hand position
/// frame is 16 bytes before stuffing).
pub const MAX_FRAME: usize = 96;
/// Longest wait for the child's acknowledgement of [`Watchdog::detach`].
const ACK_WAIT: Duration = Duration::from_millis(100);
/// Longest wait for the child to exit after [`Watchdog::end`].
const EXIT_WAIT: Duration = Duration::from_millis(200);

/// Settings of a [`Watchdog`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WatchdogConfig {
    /// While armed, the child acts when no heartbeat came for this long.
    pub heartbeat_timeout: Duration,
    /// How long the child repeats the open command once it acts.
    pub open_for: Duration,
    /// Interval between those open commands.
    pub repeat_every: Duration,
    /// `SCHED_FIFO` priority of the child (1–99); 0 leaves it at the normal
    /// policy. Where the host refuses it the child raises its nice level
    /// instead (also best effort).
    pub rt_priority: i32,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        WatchdogConfig {
            heartbeat_timeout: DEFAULT_HEARTBEAT_TIMEOUT,
            open_for: DEFAULT_OPEN_FOR,
            repeat_every: DEFAULT_REPEAT_EVERY,
            rt_priority: 0,
        }
    }
}

impl WatchdogConfig {
    /// Checks the settings; the error names the setting and its range.
    pub fn validate(&self) -> Result<(), WatchdogError> {
        let ms = Duration::from_millis;
        let bad = |name: &'static str, value: String, expected: &'static str| {
            Err(WatchdogError::Setting {
                name,
                value,
                expected,
            })
        };
        if !(ms(20)..=ms(1000)).contains(&self.heartbeat_timeout) {
            return bad(
                "heartbeat_timeout",
                format!("{:?}", self.heartbeat_timeout),
                "20 ms to 1 s",
            );
        }
        if !(ms(50)..=ms(5000)).contains(&self.open_for) {
            return bad("open_for", format!("{:?}", self.open_for), "50 ms to 5 s");
        }
        if !(ms(1)..=ms(100)).contains(&self.repeat_every) {
            return bad(
                "repeat_every",
                format!("{:?}", self.repeat_every),
                "1 to 100 ms",
            );
        }
        if !(0..=99).contains(&self.rt_priority) {
            return bad("rt_priority", self.rt_priority.to_string(), "0 (off) to 99");
        }
        Ok(())
    }
}

/// Errors of the watchdog.
#[derive(Debug, Error)]
pub enum WatchdogError {
    /// A setting is out of range.
    #[error("invalid watchdog setting {name} = {value}: expected {expected}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: String,
        /// What is accepted.
        expected: &'static str,
    },
    /// The watchdog process could not be started.
    #[error("cannot start the watchdog process: {what}")]
    Spawn {
        /// The step that failed.
        what: &'static str,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// The open command does not fit the child's buffer.
    #[error("the open command is {0} bytes, the watchdog keeps at most {MAX_FRAME}")]
    FrameTooLong(usize),
    /// The watchdog acted (it judged the controller frozen) or is gone; it
    /// has commanded the hand open, and the controller must not command it
    /// again.
    #[error(
        "the watchdog has commanded the hand open (no heartbeat within its bound, or it died); the run cannot go on"
    )]
    Fired,
    /// A message to the watchdog could not be sent.
    #[error("cannot talk to the watchdog process")]
    Io(#[source] io::Error),
}

/// Message tags of the controller → watchdog protocol (one datagram each).
mod tag {
    /// Attach: the port descriptor (`SCM_RIGHTS`) and the open command.
    pub const ATTACH: u8 = b'F';
    /// Detach: close the port descriptor, then acknowledge with `DETACHED`.
    pub const DETACH: u8 = b'X';
    /// The acknowledgement of a detach (watchdog → controller).
    pub const DETACHED: u8 = b'x';
    /// Arm the heartbeat check.
    pub const ARM: u8 = b'A';
    /// A heartbeat.
    pub const BEAT: u8 = b'B';
    /// Pause the heartbeat check.
    pub const PAUSE: u8 = b'P';
    /// Resume the heartbeat check.
    pub const RESUME: u8 = b'R';
    /// Clean end: exit without writing.
    pub const DISARM: u8 = b'D';
    /// Command the hand open now, quietly, then exit (the controller is
    /// ending without having opened it).
    pub const OPEN_NOW: u8 = b'O';
}

/// The controller's handle on its watchdog process.
#[derive(Debug)]
pub struct Watchdog {
    sock: OwnedFd,
    pid: libc::pid_t,
    config: WatchdogConfig,
    armed: AtomicBool,
    fired: AtomicBool,
    done: AtomicBool,
}

fn os_err(what: &'static str) -> WatchdogError {
    WatchdogError::Spawn {
        what,
        source: io::Error::last_os_error(),
    }
}

impl Watchdog {
    /// Forks the watchdog process. Call it early, before large allocations
    /// (the child keeps a copy-on-write image of the process as it is now)
    /// and before the hand is first commanded.
    pub fn spawn(config: WatchdogConfig) -> Result<Watchdog, WatchdogError> {
        config.validate()?;
        let mut fds = [-1 as RawFd; 2];
        // SAFETY: fds is a valid array of two descriptors for the kernel
        // to fill.
        let rc = unsafe {
            libc::socketpair(
                libc::AF_UNIX,
                libc::SOCK_SEQPACKET | libc::SOCK_CLOEXEC,
                0,
                fds.as_mut_ptr(),
            )
        };
        if rc != 0 {
            return Err(os_err("socketpair"));
        }
        // SAFETY: both descriptors were just created and are owned here.
        let (ours, theirs) =
            unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let plan = child::Plan::new(&config, theirs.as_raw_fd());
        // SAFETY: the child branch runs only `child::main`, which makes
        // async-signal-safe system calls on memory prepared before the fork
        // (no allocation, no lock, no destructor) and ends in `_exit`.
        let pid = unsafe { libc::fork() };
        if pid < 0 {
            return Err(os_err("fork"));
        }
        if pid == 0 {
            // SAFETY: see above; never returns.
            unsafe { child::main(&plan) }
        }
        drop(theirs);
        tracing::debug!(pid, "watchdog process started");
        Ok(Watchdog {
            sock: ours,
            pid,
            config,
            armed: AtomicBool::new(false),
            fired: AtomicBool::new(false),
            done: AtomicBool::new(false),
        })
    }

    /// The watchdog's process id.
    pub fn pid(&self) -> u32 {
        self.pid as u32
    }

    /// Its settings.
    pub fn config(&self) -> &WatchdogConfig {
        &self.config
    }

    /// Whether the heartbeat check is armed.
    pub fn is_armed(&self) -> bool {
        self.armed.load(Ordering::Relaxed)
    }

    /// Whether the watchdog has acted (or is gone).
    pub fn has_fired(&self) -> bool {
        self.fired.load(Ordering::Relaxed)
    }

    fn send(&self, msg: &[u8], fd: Option<RawFd>) -> Result<(), WatchdogError> {
        if self.has_fired() {
            return Err(WatchdogError::Fired);
        }
        let mut iov = libc::iovec {
            iov_base: msg.as_ptr() as *mut libc::c_void,
            iov_len: msg.len(),
        };
        // Room for one descriptor, aligned for cmsghdr.
        let mut cbuf = [0u64; 4];
        // SAFETY: a zeroed msghdr is valid; every pointer set below points
        // at live locals for the duration of the call.
        let rc = unsafe {
            let mut hdr: libc::msghdr = std::mem::zeroed();
            hdr.msg_iov = &mut iov;
            hdr.msg_iovlen = 1;
            if let Some(fd) = fd {
                let space = libc::CMSG_SPACE(std::mem::size_of::<RawFd>() as u32) as usize;
                hdr.msg_control = cbuf.as_mut_ptr().cast();
                hdr.msg_controllen = space as _;
                let c = libc::CMSG_FIRSTHDR(&hdr);
                (*c).cmsg_level = libc::SOL_SOCKET;
                (*c).cmsg_type = libc::SCM_RIGHTS;
                (*c).cmsg_len = libc::CMSG_LEN(std::mem::size_of::<RawFd>() as u32) as _;
                std::ptr::write_unaligned(libc::CMSG_DATA(c).cast::<RawFd>(), fd);
            }
            libc::sendmsg(
                self.sock.as_raw_fd(),
                &hdr,
                libc::MSG_NOSIGNAL | libc::MSG_DONTWAIT,
            )
        };
        if rc >= 0 {
            return Ok(());
        }
        let e = io::Error::last_os_error();
        match e.raw_os_error() {
            // A full socket buffer: the child is behind on messages it will
            // still read; a heartbeat may be dropped without harm.
            Some(libc::EAGAIN) if msg[0] == tag::BEAT => Ok(()),
            Some(libc::EPIPE | libc::ECONNRESET | libc::ENOTCONN) => {
                self.fired.store(true, Ordering::Relaxed);
                Err(WatchdogError::Fired)
            }
            _ => Err(WatchdogError::Io(e)),
        }
    }

    /// Hands the watchdog a duplicate of `fd` (the hand's serial port) and
    /// the encoded open command to write on it; replaces what it had.
    pub fn attach(&self, fd: RawFd, open_frame: &[u8]) -> Result<(), WatchdogError> {
        if open_frame.len() > MAX_FRAME {
            return Err(WatchdogError::FrameTooLong(open_frame.len()));
        }
        let mut msg = [0u8; MAX_FRAME + 1];
        msg[0] = tag::ATTACH;
        msg[1..=open_frame.len()].copy_from_slice(open_frame);
        self.send(&msg[..=open_frame.len()], Some(fd))
    }

    /// Makes the watchdog close its copy of the port and waits (at most
    /// 100 ms) until it has, so the port can be reopened exclusively.
    pub fn detach(&self) -> Result<(), WatchdogError> {
        self.send(&[tag::DETACH], None)?;
        let t0 = Instant::now();
        loop {
            let left = ACK_WAIT.saturating_sub(t0.elapsed());
            let mut pfd = libc::pollfd {
                fd: self.sock.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            let n = unsafe { libc::poll(&mut pfd, 1, left.as_millis() as libc::c_int) };
            if n <= 0 {
                if n < 0 && io::Error::last_os_error().kind() == io::ErrorKind::Interrupted {
                    continue;
                }
                return Ok(());
            }
            let mut b = [0u8; 8];
            // SAFETY: b is a valid buffer of its length.
            let r = unsafe {
                libc::recv(
                    self.sock.as_raw_fd(),
                    b.as_mut_ptr().cast(),
                    b.len(),
                    libc::MSG_DONTWAIT,
                )
            };
            if r == 0 {
                self.fired.store(true, Ordering::Relaxed);
                return Err(WatchdogError::Fired);
            }
            if r > 0 && b[0] == tag::DETACHED {
                return Ok(());
            }
            if t0.elapsed() >= ACK_WAIT {
                return Ok(());
            }
        }
    }

    /// Starts the heartbeat check: from now on a gap of more than the
    /// heartbeat bound between [`Watchdog::beat`]s makes it act.
    pub fn arm(&self) -> Result<(), WatchdogError> {
        self.send(&[tag::ARM], None)?;
        self.armed.store(true, Ordering::Relaxed);
        Ok(())
    }

    /// One heartbeat (never blocks); [`WatchdogError::Fired`] once the
    /// watchdog has acted.
    pub fn beat(&self) -> Result<(), WatchdogError> {
        self.send(&[tag::BEAT], None)
    }

    /// Suspends the heartbeat check (the hand was opened before a
    /// deliberate stop); the watchdog still acts if the controller dies.
    pub fn pause(&self) -> Result<(), WatchdogError> {
        self.send(&[tag::PAUSE], None)
    }

    /// Resumes the heartbeat check after [`Watchdog::pause`].
    pub fn resume(&self) -> Result<(), WatchdogError> {
        self.send(&[tag::RESUME], None)
    }

    /// Makes the watchdog command the hand open now (for its usual
    /// [`WatchdogConfig::open_for`]) and exit, without a message: for a
    /// controller that ends without having opened the hand itself. Waits
    /// up to 100 ms for it to start.
    pub fn open_now(&self) {
        if self.done.swap(true, Ordering::SeqCst) {
            return;
        }
        if self.send(&[tag::OPEN_NOW], None).is_ok() {
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Ends the watchdog without it writing anything (the run ended and
    /// the controller commanded the hand open itself); waits briefly for
    /// it to exit. Later calls do nothing.
    pub fn end(&self) {
        if self.done.swap(true, Ordering::SeqCst) {
            return;
        }
        let _ = self.send(&[tag::DISARM], None);
        self.armed.store(false, Ordering::Relaxed);
        let t0 = Instant::now();
        loop {
            let mut status = 0;
            // SAFETY: waits for our own child without blocking.
            let r = unsafe { libc::waitpid(self.pid, &mut status, libc::WNOHANG) };
            if r != 0 || t0.elapsed() >= EXIT_WAIT {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Drop for Watchdog {
    /// A watchdog dropped without [`Watchdog::end`] (the controller is
    /// unwinding) closes the socket: the child then acts, as for a death.
    fn drop(&mut self) {
        if !self.done.load(Ordering::SeqCst) {
            // Reap it later if we can; the socket closes with `sock`.
            let mut status = 0;
            // SAFETY: a non-blocking wait for our own child.
            unsafe { libc::waitpid(self.pid, &mut status, libc::WNOHANG) };
        }
    }
}

/// The child process: everything it needs is prepared before the fork.
mod child {
    use super::{MAX_FRAME, WatchdogConfig, tag};
    use std::os::fd::RawFd;

    /// Descriptor number the child moves the socket to.
    const SOCK_FD: RawFd = 3;
    /// Descriptor number the child keeps the port at.
    const PORT_FD: RawFd = 4;

    /// What the child knows, fixed before the fork.
    pub(super) struct Plan {
        sock: RawFd,
        heartbeat_ms: i64,
        open_for_ms: i64,
        repeat_ms: i64,
        rt_priority: i32,
    }

    impl Plan {
        pub(super) fn new(c: &WatchdogConfig, sock: RawFd) -> Plan {
            Plan {
                sock,
                heartbeat_ms: c.heartbeat_timeout.as_millis() as i64,
                open_for_ms: c.open_for.as_millis() as i64,
                repeat_ms: c.repeat_every.as_millis().max(1) as i64,
                rt_priority: c.rt_priority,
            }
        }
    }

    fn now_ms() -> i64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: ts is a valid timespec.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec * 1000 + ts.tv_nsec / 1_000_000
    }

    fn sleep_ms(ms: i64) {
        let ts = libc::timespec {
            tv_sec: ms / 1000,
            tv_nsec: (ms % 1000) * 1_000_000,
        };
        // SAFETY: valid timespec; the remainder is not needed.
        unsafe { libc::nanosleep(&ts, std::ptr::null_mut()) };
    }

    fn say(parts: &[&[u8]]) {
        for p in parts {
            // SAFETY: writes a valid buffer to stderr.
            unsafe { libc::write(2, p.as_ptr().cast(), p.len()) };
        }
    }

    /// Writes `n` in decimal into `buf`; returns the digits.
    fn decimal(mut n: u64, buf: &mut [u8; 20]) -> &[u8] {
        let mut i = buf.len();
        loop {
            i -= 1;
            buf[i] = b'0' + (n % 10) as u8;
            n /= 10;
            if n == 0 || i == 0 {
                break;
            }
        }
        &buf[i..]
    }

    /// The signals the child ignores: those a terminal or a supervisor
    /// sends to the whole group, and the ones a write could raise.
    const IGNORED: [libc::c_int; 12] = [
        libc::SIGINT,
        libc::SIGQUIT,
        libc::SIGTERM,
        libc::SIGHUP,
        libc::SIGTSTP,
        libc::SIGTTIN,
        libc::SIGTTOU,
        libc::SIGPIPE,
        libc::SIGXFSZ,
        libc::SIGUSR1,
        libc::SIGUSR2,
        libc::SIGALRM,
    ];

    /// Prepares the child: descriptors, signals, priority.
    unsafe fn setup(plan: &Plan) {
        unsafe {
            // Move the socket to SOCK_FD and close everything else but
            // stderr (other watchdogs' sockets, the simulator's pty master,
            // pipes a test waits on).
            let hi = libc::fcntl(plan.sock, libc::F_DUPFD, 10);
            libc::dup2(hi, SOCK_FD);
            if libc::syscall(libc::SYS_close_range, PORT_FD as u32, u32::MAX, 0u32) != 0 {
                for fd in PORT_FD..4096 {
                    libc::close(fd);
                }
            }
            libc::close(0);
            libc::close(1);
            for sig in IGNORED {
                libc::signal(sig, libc::SIG_IGN);
            }
            // Unblock everything the parent's thread may have blocked.
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            libc::pthread_sigmask(libc::SIG_SETMASK, &set, std::ptr::null_mut());
            // Out of the terminal's foreground group: Ctrl-C and Ctrl-Z
            // reach the controller, not the watchdog.
            libc::setpgid(0, 0);
            let mut ok = false;
            if plan.rt_priority > 0 {
                let p = libc::sched_param {
                    sched_priority: plan.rt_priority,
                };
                ok = libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0;
            }
            if !ok {
                libc::setpriority(libc::PRIO_PROCESS, 0, -10);
            }
            // The OOM killer should take the controller, never its
            // watchdog (allowed for root only; best effort).
            let path = b"/proc/self/oom_score_adj\0";
            let fd = libc::open(path.as_ptr().cast(), libc::O_WRONLY | libc::O_CLOEXEC);
            if fd >= 0 {
                let v = b"-1000";
                libc::write(fd, v.as_ptr().cast(), v.len());
                libc::close(fd);
            }
        }
    }

    /// The child's whole life; ends in `_exit`.
    pub(super) unsafe fn main(plan: &Plan) -> ! {
        unsafe {
            setup(plan);
            let mut frame = [0u8; MAX_FRAME];
            let mut frame_len = 0usize;
            let mut port: RawFd = -1;
            let mut armed = false;
            let mut paused = false;
            let mut deadline = i64::MAX;
            let mut buf = [0u8; MAX_FRAME + 8];
            let mut cbuf = [0u64; 8];
            loop {
                let watching = armed && !paused;
                let timeout = if watching {
                    (deadline - now_ms()).max(0).min(i32::MAX as i64) as libc::c_int
                } else {
                    -1
                };
                let mut pfd = libc::pollfd {
                    fd: SOCK_FD,
                    events: libc::POLLIN,
                    revents: 0,
                };
                let n = libc::poll(&mut pfd, 1, timeout);
                if n < 0 {
                    if *libc::__errno_location() == libc::EINTR {
                        continue;
                    }
                    act(plan, port, &frame[..frame_len], Reason::Lost);
                }
                if n == 0 {
                    if watching && now_ms() >= deadline {
                        act(plan, port, &frame[..frame_len], Reason::Silent);
                    }
                    continue;
                }
                let mut iov = libc::iovec {
                    iov_base: buf.as_mut_ptr().cast(),
                    iov_len: buf.len(),
                };
                let mut hdr: libc::msghdr = std::mem::zeroed();
                hdr.msg_iov = &mut iov;
                hdr.msg_iovlen = 1;
                hdr.msg_control = cbuf.as_mut_ptr().cast();
                hdr.msg_controllen = std::mem::size_of_val(&cbuf) as _;
                let r = libc::recvmsg(SOCK_FD, &mut hdr, libc::MSG_CMSG_CLOEXEC);
                if r < 0 {
                    if *libc::__errno_location() == libc::EINTR {
                        continue;
                    }
                    act(plan, port, &frame[..frame_len], Reason::Lost);
                }
                if r == 0 {
                    // The controller's end closed without a disarm: it died.
                    act(plan, port, &frame[..frame_len], Reason::Died);
                }
                let r = r as usize;
                // A descriptor that came with the message.
                let mut got_fd: RawFd = -1;
                let mut c = libc::CMSG_FIRSTHDR(&hdr);
                while !c.is_null() {
                    if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_RIGHTS {
                        let fd = std::ptr::read_unaligned(libc::CMSG_DATA(c).cast::<RawFd>());
                        if got_fd >= 0 {
                            libc::close(got_fd);
                        }
                        got_fd = fd;
                    }
                    c = libc::CMSG_NXTHDR(&hdr, c);
                }
                match buf[0] {
                    tag::ATTACH if got_fd >= 0 => {
                        libc::dup2(got_fd, PORT_FD);
                        libc::close(got_fd);
                        port = PORT_FD;
                        frame_len = (r - 1).min(MAX_FRAME);
                        frame[..frame_len].copy_from_slice(&buf[1..1 + frame_len]);
                    }
                    tag::DETACH => {
                        if port >= 0 {
                            libc::close(port);
                            port = -1;
                        }
                        let ack = [tag::DETACHED];
                        libc::send(SOCK_FD, ack.as_ptr().cast(), 1, libc::MSG_NOSIGNAL);
                    }
                    tag::ARM => {
                        armed = true;
                        paused = false;
                        deadline = now_ms() + plan.heartbeat_ms;
                    }
                    tag::BEAT | tag::RESUME => {
                        paused = false;
                        deadline = now_ms() + plan.heartbeat_ms;
                    }
                    tag::PAUSE => paused = true,
                    tag::DISARM => libc::_exit(0),
                    tag::OPEN_NOW => act(plan, port, &frame[..frame_len], Reason::Asked),
                    _ => {}
                }
                if got_fd >= 0 && buf[0] != tag::ATTACH {
                    libc::close(got_fd);
                }
            }
        }
    }

    /// Why the watchdog acts.
    #[derive(Clone, Copy)]
    enum Reason {
        /// The controller's end of the socket closed.
        Died,
        /// No heartbeat within the bound.
        Silent,
        /// The socket failed.
        Lost,
        /// The controller asked for it ([`super::Watchdog::open_now`]).
        Asked,
    }

    /// Commands the hand open for `open_for`, says why, and exits.
    unsafe fn act(plan: &Plan, port: RawFd, frame: &[u8], why: Reason) -> ! {
        unsafe {
            // First, so a controller that wakes up sees that it fired.
            libc::close(SOCK_FD);
            let t0 = now_ms();
            let mut writes = 0u64;
            if port >= 0 && !frame.is_empty() {
                loop {
                    if libc::write(port, frame.as_ptr().cast(), frame.len()) == frame.len() as isize
                    {
                        writes += 1;
                    }
                    if now_ms() - t0 >= plan.open_for_ms {
                        break;
                    }
                    sleep_ms(plan.repeat_ms);
                }
            }
            let why: &[u8] = match why {
                Reason::Died => b"the controller died",
                Reason::Silent => b"no heartbeat from the controller",
                Reason::Lost => b"its link to the controller failed",
                // The controller reports this end itself.
                Reason::Asked => libc::_exit(if writes > 0 { 0 } else { 1 }),
            };
            let mut d1 = [0u8; 20];
            let mut d2 = [0u8; 20];
            if port < 0 || frame.is_empty() {
                // No hand was attached (the controller ended while starting
                // up): nothing to open, nothing to say.
            } else {
                say(&[
                    b"autograsp watchdog: ",
                    why,
                    b"; open commands written: ",
                    decimal(writes, &mut d1),
                    b" over ",
                    decimal((now_ms() - t0).max(0) as u64, &mut d2),
                    b" ms\n",
                ]);
            }
            libc::_exit(if writes > 0 { 0 } else { 1 })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pipe() -> (OwnedFd, OwnedFd) {
        let mut fds = [-1; 2];
        // SAFETY: valid array for the kernel to fill.
        assert_eq!(unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) }, 0);
        // SAFETY: just created, owned here.
        unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) }
    }

    fn readable_within(fd: &OwnedFd, ms: i32) -> bool {
        let mut pfd = libc::pollfd {
            fd: fd.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        unsafe { libc::poll(&mut pfd, 1, ms) > 0 }
    }

    fn read_some(fd: &OwnedFd) -> Vec<u8> {
        let mut b = [0u8; 256];
        // SAFETY: valid buffer.
        let n = unsafe { libc::read(fd.as_raw_fd(), b.as_mut_ptr().cast(), b.len()) };
        b[..n.max(0) as usize].to_vec()
    }

    fn quick() -> WatchdogConfig {
        WatchdogConfig {
            heartbeat_timeout: Duration::from_millis(60),
            open_for: Duration::from_millis(60),
            repeat_every: Duration::from_millis(10),
            rt_priority: 0,
        }
    }

    #[test]
    fn settings_are_checked() {
        let mut c = quick();
        c.heartbeat_timeout = Duration::from_millis(5);
        let e = Watchdog::spawn(c).unwrap_err();
        assert!(e.to_string().contains("heartbeat_timeout"), "{e}");
    }

    #[test]
    fn beating_keeps_it_quiet_and_disarm_writes_nothing() {
        let (r, w) = pipe();
        let wd = Watchdog::spawn(quick()).unwrap();
        wd.attach(w.as_raw_fd(), b"OPEN").unwrap();
        drop(w);
        wd.arm().unwrap();
        for _ in 0..15 {
            wd.beat().unwrap();
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(!readable_within(&r, 0), "wrote while beaten");
        wd.end();
        // The pipe's last writer (the child) is gone: EOF, nothing written.
        assert!(readable_within(&r, 500));
        assert!(read_some(&r).is_empty());
    }

    #[test]
    fn silence_makes_it_open_and_then_beats_fail() {
        let (r, w) = pipe();
        let wd = Watchdog::spawn(quick()).unwrap();
        wd.attach(w.as_raw_fd(), b"OPEN").unwrap();
        drop(w);
        wd.arm().unwrap();
        let t0 = Instant::now();
        assert!(readable_within(&r, 1000), "no open command");
        let took = t0.elapsed();
        assert!(took >= Duration::from_millis(55), "acted early: {took:?}");
        assert!(read_some(&r).starts_with(b"OPEN"));
        std::thread::sleep(Duration::from_millis(20));
        assert!(matches!(wd.beat(), Err(WatchdogError::Fired)));
        assert!(wd.has_fired());
    }

    #[test]
    fn a_dropped_controller_end_makes_it_open() {
        let (r, w) = pipe();
        let wd = Watchdog::spawn(quick()).unwrap();
        wd.attach(w.as_raw_fd(), b"OPEN").unwrap();
        drop(w);
        // Not armed: only the death of the controller (its end closing)
        // counts.
        std::thread::sleep(Duration::from_millis(100));
        assert!(!readable_within(&r, 0));
        drop(wd);
        assert!(readable_within(&r, 1000), "no open command after the drop");
        assert!(read_some(&r).starts_with(b"OPEN"));
    }

    #[test]
    fn open_now_writes_the_open_command_at_once() {
        let (r, w) = pipe();
        let wd = Watchdog::spawn(quick()).unwrap();
        wd.attach(w.as_raw_fd(), b"OPEN").unwrap();
        drop(w);
        wd.arm().unwrap();
        wd.open_now();
        assert!(readable_within(&r, 40), "not at once");
        assert!(read_some(&r).starts_with(b"OPEN"));
    }

    #[test]
    fn pause_holds_it_and_detach_closes_its_copy() {
        let (r, w) = pipe();
        let wd = Watchdog::spawn(quick()).unwrap();
        wd.attach(w.as_raw_fd(), b"OPEN").unwrap();
        drop(w);
        wd.arm().unwrap();
        wd.pause().unwrap();
        std::thread::sleep(Duration::from_millis(150));
        assert!(!readable_within(&r, 0), "acted while paused");
        wd.resume().unwrap();
        wd.beat().unwrap();
        wd.detach().unwrap();
        // Its copy was the pipe's only writer: EOF at once.
        assert!(readable_within(&r, 200));
        assert!(read_some(&r).is_empty());
        wd.end();
    }
}
