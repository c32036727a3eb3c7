//! `keys`: the terminal keyboard, in raw mode (crossterm), restored when
//! the source is dropped.
//!
//! As `--teleop keys` (trying the pipeline by hand): `o` open, `c` close
//! (the [`CLOSE_GRIP_DEG`](super::CLOSE_GRIP_DEG) power grip), `p` pinch
//! (index and thumb), `↑`/`+` close every joint 10° more, `↓`/`-` open
//! 10°. As `--override keys`: `o` open, `c` close, `h` hold, `a` back to
//! the policy. In both, `q`, `Esc` or Ctrl-C stop the run like SIGINT
//! (raw mode turns Ctrl-C into a key, so the source does it).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crossterm::event::{Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};

use super::{
    CLOSE_GRIP_DEG, ControlMode, Latest, ModeSource, SourceCounts, TargetSource, TeleopError,
};
use crate::control::StopFlag;
use crate::protocol::{JOINT_RANGES_DEG, NUM_JOINTS, OPEN_POSITION_DEG};

/// The pinch of `--teleop keys`: index and thumb.
pub const PINCH_DEG: [f32; NUM_JOINTS] = [60.0, 0.0, 0.0, 0.0, 55.0, -50.0];
/// One arrow press, degrees.
pub const KEY_STEP_DEG: f32 = 10.0;

/// What a key asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KeyAction<T> {
    /// A new value.
    Value(T),
    /// Stop the run.
    Stop,
    /// Nothing (another key).
    Ignore,
}

/// Whether a key event is a stop request (`q`, `Esc`, Ctrl-C).
fn is_stop(k: &KeyEvent) -> bool {
    matches!(k.code, KeyCode::Char('q') | KeyCode::Esc)
        || (k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL))
}

/// The `--teleop keys` mapping from the current target.
pub fn target_key(current: &[f32; NUM_JOINTS], k: &KeyEvent) -> KeyAction<[f32; NUM_JOINTS]> {
    if is_stop(k) {
        return KeyAction::Stop;
    }
    let nudge = |sign: f32| {
        let mut t = *current;
        for (j, v) in t.iter_mut().enumerate() {
            let (lo, hi) = JOINT_RANGES_DEG[j];
            // The rotator closes toward negative angles.
            let dir = if hi <= 0.0 { -sign } else { sign };
            *v = (*v + dir * KEY_STEP_DEG).clamp(lo, hi);
        }
        t
    };
    match k.code {
        KeyCode::Char('o') => KeyAction::Value(OPEN_POSITION_DEG),
        KeyCode::Char('c') => KeyAction::Value(CLOSE_GRIP_DEG),
        KeyCode::Char('p') => KeyAction::Value(PINCH_DEG),
        KeyCode::Up | KeyCode::Char('+') => KeyAction::Value(nudge(1.0)),
        KeyCode::Down | KeyCode::Char('-') => KeyAction::Value(nudge(-1.0)),
        _ => KeyAction::Ignore,
    }
}

/// The `--override keys` mapping.
pub fn mode_key(k: &KeyEvent) -> KeyAction<ControlMode> {
    if is_stop(k) {
        return KeyAction::Stop;
    }
    match k.code {
        KeyCode::Char(c) => {
            ControlMode::parse(&c.to_string()).map_or(KeyAction::Ignore, KeyAction::Value)
        }
        _ => KeyAction::Ignore,
    }
}

/// The raw-mode terminal and its reading thread.
struct Keyboard<T> {
    latest: Latest<T>,
    counts: SourceCounts,
    halt: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl<T: Copy + Send + 'static> Keyboard<T> {
    fn spawn(
        stop: StopFlag,
        initial: T,
        mut map: impl FnMut(&T, &KeyEvent) -> KeyAction<T> + Send + 'static,
    ) -> Result<Self, TeleopError> {
        use std::io::IsTerminal;
        if !std::io::stdin().is_terminal() {
            return Err(TeleopError::Terminal(
                "standard input is not a terminal".into(),
            ));
        }
        crossterm::terminal::enable_raw_mode()
            .map_err(|e| TeleopError::Terminal(format!("cannot enter raw mode: {e}")))?;
        let latest = Latest::new();
        let counts = SourceCounts::default();
        let halt = Arc::new(AtomicBool::new(false));
        let (cell, c, h) = (latest.clone(), counts.clone(), Arc::clone(&halt));
        let thread = std::thread::Builder::new()
            .name("keys".into())
            .spawn(move || {
                let mut current = initial;
                while !h.load(Ordering::Relaxed) {
                    match crossterm::event::poll(Duration::from_millis(50)) {
                        Ok(true) => {}
                        Ok(false) => continue,
                        Err(_) => break,
                    }
                    let Ok(Event::Key(k)) = crossterm::event::read() else {
                        continue;
                    };
                    if k.kind == KeyEventKind::Release {
                        continue;
                    }
                    match map(&current, &k) {
                        KeyAction::Value(v) => {
                            current = v;
                            cell.set(v);
                            c.accept();
                        }
                        KeyAction::Stop => stop.stop(),
                        KeyAction::Ignore => c.reject(),
                    }
                }
            });
        let thread = match thread {
            Ok(t) => t,
            Err(e) => {
                let _ = crossterm::terminal::disable_raw_mode();
                return Err(TeleopError::Thread("keys", e));
            }
        };
        Ok(Keyboard {
            latest,
            counts,
            halt,
            thread: Some(thread),
        })
    }
}

impl<T> Drop for Keyboard<T> {
    fn drop(&mut self) {
        self.halt.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = crossterm::terminal::disable_raw_mode();
    }
}

/// `--teleop keys`.
pub struct KeyTargets {
    kb: Keyboard<[f32; NUM_JOINTS]>,
    last: Option<[f32; NUM_JOINTS]>,
}

impl KeyTargets {
    /// Puts the terminal in raw mode and starts reading keys; `stop` is
    /// set by `q`, `Esc` and Ctrl-C.
    pub fn open(stop: StopFlag) -> Result<Self, TeleopError> {
        Ok(KeyTargets {
            kb: Keyboard::spawn(stop, OPEN_POSITION_DEG, target_key)?,
            last: None,
        })
    }
}

impl TargetSource for KeyTargets {
    fn target(&mut self, _step: u64) -> Option<[f32; NUM_JOINTS]> {
        if let Some(v) = self.kb.latest.poll() {
            self.last = Some(v);
        }
        self.last
    }

    fn counts(&self) -> SourceCounts {
        self.kb.counts.clone()
    }
}

/// `--override keys`.
pub struct KeyModes {
    kb: Keyboard<ControlMode>,
}

impl KeyModes {
    /// Puts the terminal in raw mode and starts reading keys; `stop` is
    /// set by `q`, `Esc` and Ctrl-C.
    pub fn open(stop: StopFlag) -> Result<Self, TeleopError> {
        Ok(KeyModes {
            kb: Keyboard::spawn(stop, ControlMode::Auto, |_, k| mode_key(k))?,
        })
    }
}

impl ModeSource for KeyModes {
    fn poll(&mut self) -> Option<ControlMode> {
        self.kb.latest.poll()
    }

    fn counts(&self) -> SourceCounts {
        self.kb.counts.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(c: KeyCode) -> KeyEvent {
        KeyEvent::new(c, KeyModifiers::NONE)
    }

    #[test]
    fn key_maps() {
        let open = OPEN_POSITION_DEG;
        assert_eq!(
            target_key(&open, &key(KeyCode::Char('c'))),
            KeyAction::Value(CLOSE_GRIP_DEG)
        );
        let KeyAction::Value(up) = target_key(&open, &key(KeyCode::Up)) else {
            panic!()
        };
        assert_eq!(up, [10.0, 10.0, 10.0, 10.0, 10.0, -10.0]);
        let KeyAction::Value(down) = target_key(&open, &key(KeyCode::Down)) else {
            panic!()
        };
        assert_eq!(down, open, "clamped at open");
        assert_eq!(
            target_key(&open, &key(KeyCode::Char('x'))),
            KeyAction::Ignore
        );
        let ctrl_c = KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL);
        assert_eq!(target_key(&open, &ctrl_c), KeyAction::Stop);
        assert_eq!(mode_key(&ctrl_c), KeyAction::Stop);
        assert_eq!(
            mode_key(&key(KeyCode::Char('h'))),
            KeyAction::Value(ControlMode::Hold)
        );
        assert_eq!(
            mode_key(&key(KeyCode::Char('a'))),
            KeyAction::Value(ControlMode::Auto)
        );
        assert_eq!(mode_key(&key(KeyCode::Char('z'))), KeyAction::Ignore);
    }

    #[test]
    fn without_a_terminal_it_is_one_error() {
        use std::io::IsTerminal;
        if std::io::stdin().is_terminal() {
            return; // Run by hand in a terminal: nothing to check here.
        }
        let e = KeyTargets::open(StopFlag::new()).err().unwrap();
        assert!(e.to_string().contains("not a terminal"), "{e}");
    }
}
