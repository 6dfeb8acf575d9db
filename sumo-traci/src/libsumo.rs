//! SUMO in this process, through libsumo (feature `libsumo`): a simulation without a TCP round trip per step.
//!
//! libsumo is SUMO's TraCI API compiled as a C++ library (the eclipse-sumo wheel ships it, `libsumocpp.so`,
//! with its headers). A small C++ shim (`csrc/libsumo_shim.cpp`, compiled by this crate's build script) gives
//! it a C ABI: every call catches SUMO's exceptions and returns a status, and one call per step returns the
//! whole step (time, every vehicle with seven variables, departed / arrived / colliding ids, collision records)
//! in one buffer, decoded here into the same [`StepResult`] the TraCI client produces, so that code driving
//! SUMO can run on either.
//!
//! What differs from TraCI:
//! - SUMO's global state makes it **one simulation per process** at a time: [`Libsumo::start`] refuses a
//!   second one while the first is open ([`TraciError::LibsumoBusy`]).
//! - SUMO prints its warnings on this process's stderr (and into `--log`), not into a child's pipe.
//! - A SUMO that *crashes* takes this process with it; an error it reports (bad option, unknown vehicle, a
//!   failing step) comes back as [`TraciError::Libsumo`] naming the call.
//! - A step reports every vehicle in the network (`Vehicle.getIDList`) with speed, acceleration, position,
//!   angle, lane position, CO2 emission and lane id (the other [`VehicleVars`] fields are `None`), where a
//!   TraCI client reports what it subscribed to; with a junction context subscription whose range covers
//!   the whole network, the same set.
//!
//! The build needs a C++17 compiler and SUMO's libsumo headers and library: `$SUMO_HOME` (an eclipse-sumo
//! install with `include/libsumo/libsumo.h`), else the `.venv` beside this crate's directory
//! (`.venv/lib/python*/site-packages/sumo`). The binaries find `libsumocpp.so` where it was at build time.

use std::collections::BTreeMap;
use std::ffi::{OsStr, c_char, c_int};
use std::os::unix::ffi::OsStrExt;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::{Result, TraciError};
use crate::response::{Collision, StepResult, VehicleVars};

unsafe extern "C" {
    fn sumo_traci_last_error(text: *mut *const c_char, len: *mut usize);
    fn sumo_traci_start(args: *const *const c_char, lens: *const usize, count: usize) -> c_int;
    fn sumo_traci_set_speed(id: *const c_char, len: usize, speed: f64) -> c_int;
    fn sumo_traci_set_speed_mode(id: *const c_char, len: usize, mode: c_int) -> c_int;
    fn sumo_traci_set_lane_change_mode(id: *const c_char, len: usize, mode: c_int) -> c_int;
    fn sumo_traci_step(data: *mut *const u8, len: *mut usize) -> c_int;
    fn sumo_traci_close() -> c_int;
    fn sumo_traci_divert_stdout_to_stderr() -> c_int;
}

/// Sends whatever this process prints on stdout from now on to its stderr, and returns the original stdout.
///
/// For a protocol spoken on stdout while SUMO runs in this process: SUMO and the libraries it
/// loads may write to stdout themselves, and one stray byte there would corrupt a frame. Call it before
/// anything is written to stdout (Rust's `stdout()` buffer is flushed first, but its lock must not be held).
pub fn divert_stdout() -> std::io::Result<std::fs::File> {
    use std::io::Write;
    use std::os::fd::FromRawFd;
    std::io::stdout().flush()?;
    // SAFETY: no arguments; the call only duplicates descriptors 1 and 2 of this process.
    let fd = unsafe { sumo_traci_divert_stdout_to_stderr() };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: `fd` was just created by the shim's fcntl(F_DUPFD_CLOEXEC) for this caller alone: it is open and
    // nothing else owns or closes it.
    Ok(unsafe { std::fs::File::from_raw_fd(fd) })
}

/// Set while a simulation is open in this process.
static OPEN: AtomicBool = AtomicBool::new(false);

/// The message of the shim's last failure.
fn last_error() -> String {
    let (mut text, mut len) = (std::ptr::null(), 0usize);
    // SAFETY: the shim writes a pointer to and the length of its own `std::string`, which stays alive and
    // unchanged until the next failing call; this process makes no shim call while the copy below is made
    // (a `Libsumo` is used from one thread at a time: it is not `Sync`).
    unsafe { sumo_traci_last_error(&mut text, &mut len) };
    if text.is_null() {
        return "libsumo failed without a message".into();
    }
    // SAFETY: as above, `text` points to `len` initialised bytes.
    let bytes = unsafe { std::slice::from_raw_parts(text.cast::<u8>(), len) };
    String::from_utf8_lossy(bytes).into_owned()
}

fn check(status: c_int) -> Result<()> {
    if status == 0 { Ok(()) } else { Err(TraciError::Libsumo(last_error())) }
}

/// The open libsumo simulation of this process; closing it (or dropping it) lets another one start.
#[derive(Debug)]
pub struct Libsumo {
    closed: bool,
    /// Not `Send` or `Sync`: SUMO's state belongs to the thread that started it.
    _not_send: std::marker::PhantomData<*const ()>,
}

impl Libsumo {
    /// Starts SUMO with these options (as on `sumo`'s command line: `-c cfg`, `--log file`, …).
    pub fn start<S: AsRef<OsStr>>(options: &[S]) -> Result<Libsumo> {
        if OPEN.swap(true, Ordering::AcqRel) {
            return Err(TraciError::LibsumoBusy);
        }
        let mut args: Vec<&[u8]> = vec![b"sumo"];
        args.extend(options.iter().map(|o| o.as_ref().as_bytes()));
        let pointers: Vec<*const c_char> = args.iter().map(|a| a.as_ptr().cast()).collect();
        let lens: Vec<usize> = args.iter().map(|a| a.len()).collect();
        // SAFETY: `pointers[i]` points to `lens[i]` bytes, all alive for the call; the shim copies them.
        let started = check(unsafe { sumo_traci_start(pointers.as_ptr(), lens.as_ptr(), args.len()) });
        match started {
            Ok(()) => Ok(Libsumo { closed: false, _not_send: std::marker::PhantomData }),
            Err(e) => {
                OPEN.store(false, Ordering::Release);
                Err(e)
            }
        }
    }

    /// Vehicle.setSpeed (m/s; a negative speed hands the speed back to SUMO's car-following model).
    pub fn set_speed(&mut self, vehicle: &str, speed_mps: f64) -> Result<()> {
        // SAFETY: `vehicle` is `len` valid bytes for the call; the shim copies them.
        check(unsafe { sumo_traci_set_speed(vehicle.as_ptr().cast(), vehicle.len(), speed_mps) })
    }

    /// Vehicle.setSpeedMode.
    pub fn set_speed_mode(&mut self, vehicle: &str, mode: i32) -> Result<()> {
        // SAFETY: as in `set_speed`.
        check(unsafe { sumo_traci_set_speed_mode(vehicle.as_ptr().cast(), vehicle.len(), mode) })
    }

    /// Vehicle.setLaneChangeMode.
    pub fn set_lane_change_mode(&mut self, vehicle: &str, mode: i32) -> Result<()> {
        // SAFETY: as in `set_speed`.
        check(unsafe { sumo_traci_set_lane_change_mode(vehicle.as_ptr().cast(), vehicle.len(), mode) })
    }

    /// One simulation step and its result (see the module documentation for what it holds).
    pub fn step(&mut self) -> Result<StepResult> {
        if self.closed {
            return Err(TraciError::Libsumo("the libsumo simulation is closed".into()));
        }
        let (mut data, mut len) = (std::ptr::null(), 0usize);
        // SAFETY: on success the shim points `data` at `len` bytes of its step buffer, which stays unchanged
        // until the next shim call; they are decoded (copied) before any other call.
        check(unsafe { sumo_traci_step(&mut data, &mut len) })?;
        if data.is_null() {
            return Err(TraciError::Libsumo("libsumo step returned no result".into()));
        }
        // SAFETY: as above.
        let bytes = unsafe { std::slice::from_raw_parts(data, len) };
        decode_step(bytes).map_err(|e| TraciError::Libsumo(format!("libsumo step result: {e}")))
    }

    /// Ends the simulation (SUMO writes its outputs); another one may start after it.
    pub fn close(mut self) -> Result<()> {
        self.close_now()
    }

    fn close_now(&mut self) -> Result<()> {
        if self.closed {
            return Ok(());
        }
        self.closed = true;
        // SAFETY: no arguments; SUMO's state is torn down by SUMO.
        let closed = check(unsafe { sumo_traci_close() });
        OPEN.store(false, Ordering::Release);
        closed
    }
}

impl Drop for Libsumo {
    fn drop(&mut self) {
        let _ = self.close_now();
    }
}

/// Reads the shim's step layout (native-endian u32 counts and lengths, f64 values, UTF-8 strings).
struct Cursor<'a> {
    bytes: &'a [u8],
}

/// The decoder's errors are plain messages (naming the field), wrapped into [`TraciError::Libsumo`] by
/// [`Libsumo::step`].
type Decoded<T> = core::result::Result<T, String>;

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Decoded<&'a [u8]> {
        if self.bytes.len() < n {
            return Err(format!("{what}: {n} bytes needed, {} left", self.bytes.len()));
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }

    fn u32(&mut self, what: &str) -> Decoded<usize> {
        let bytes = self.take(4, what)?;
        Ok(u32::from_ne_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize)
    }

    fn f64(&mut self, what: &str) -> Decoded<f64> {
        let bytes = self.take(8, what)?;
        let mut array = [0u8; 8];
        array.copy_from_slice(bytes);
        Ok(f64::from_ne_bytes(array))
    }

    fn string(&mut self, what: &str) -> Decoded<String> {
        let len = self.u32(what)?;
        let bytes = self.take(len, what)?;
        String::from_utf8(bytes.to_vec()).map_err(|_| format!("{what}: not UTF-8"))
    }

    fn strings(&mut self, what: &str) -> Decoded<Vec<String>> {
        let n = self.u32(what)?;
        // Each string takes at least its 4-byte length.
        if n.saturating_mul(4) > self.bytes.len() {
            return Err(format!("{what}: {n} strings announced, {} bytes left", self.bytes.len()));
        }
        (0..n).map(|_| self.string(what)).collect()
    }
}

fn decode_step(bytes: &[u8]) -> Decoded<StepResult> {
    let mut r = Cursor { bytes };
    let time = r.f64("time")?;
    let n = r.u32("vehicle count")?;
    let mut vehicles = BTreeMap::new();
    for _ in 0..n {
        let id = r.string("vehicle id")?;
        let vars = VehicleVars {
            speed: Some(r.f64("speed")?),
            acceleration: Some(r.f64("acceleration")?),
            position: Some((r.f64("x")?, r.f64("y")?)),
            angle: Some(r.f64("angle")?),
            lane_position: Some(r.f64("lane position")?),
            co2: Some(r.f64("CO2")?),
            lane_id: Some(r.string("lane id")?),
            ..VehicleVars::default()
        };
        vehicles.insert(id, vars);
    }
    let departed = r.strings("departed")?;
    let arrived = r.strings("arrived")?;
    let colliding = r.strings("colliding")?;
    let n = r.u32("collision count")?;
    let mut collisions = Vec::new();
    for _ in 0..n {
        collisions.push(Collision {
            collider: r.string("collider")?,
            victim: r.string("victim")?,
            collider_type: r.string("collider type")?,
            victim_type: r.string("victim type")?,
            collider_speed: r.f64("collider speed")?,
            victim_speed: r.f64("victim speed")?,
            kind: r.string("collision type")?,
            lane: r.string("collision lane")?,
            pos: r.f64("collision position")?,
        });
    }
    if !r.bytes.is_empty() {
        return Err(format!("{} bytes after the collisions", r.bytes.len()));
    }
    Ok(StepResult { time, vehicles, departed, arrived, colliding, collisions, ..StepResult::default() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn put_string(out: &mut Vec<u8>, s: &str) {
        out.extend_from_slice(&(s.len() as u32).to_ne_bytes());
        out.extend_from_slice(s.as_bytes());
    }

    fn step_bytes() -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(&12.5f64.to_ne_bytes());
        out.extend_from_slice(&1u32.to_ne_bytes());
        put_string(&mut out, "v1");
        for value in [8.0f64, -1.5, 10.0, 20.0, 90.0, 33.0, 2500.0] {
            out.extend_from_slice(&value.to_ne_bytes());
        }
        put_string(&mut out, "S2C_0");
        for list in [&["v2"][..], &[], &["v3", "v4"]] {
            out.extend_from_slice(&(list.len() as u32).to_ne_bytes());
            for s in list {
                put_string(&mut out, s);
            }
        }
        out.extend_from_slice(&0u32.to_ne_bytes());
        out
    }

    #[test]
    fn a_step_decodes_into_the_traci_result_shape() {
        let step = decode_step(&step_bytes()).unwrap();
        assert_eq!(step.time, 12.5);
        let v = &step.vehicles["v1"];
        assert_eq!((v.speed, v.acceleration, v.position), (Some(8.0), Some(-1.5), Some((10.0, 20.0))));
        assert_eq!((v.angle, v.lane_position, v.co2), (Some(90.0), Some(33.0), Some(2500.0)));
        assert_eq!(v.lane_id.as_deref(), Some("S2C_0"));
        assert_eq!(
            (step.departed, step.arrived, step.colliding),
            (vec!["v2".into()], vec![], vec!["v3".into(), "v4".into()])
        );
    }

    #[test]
    fn a_truncated_or_padded_step_is_an_error_naming_the_field() {
        let bytes = step_bytes();
        for cut in [0, 5, 20, bytes.len() - 1] {
            let error = decode_step(&bytes[..cut]).unwrap_err();
            assert!(error.contains("bytes"), "{error}");
        }
        let mut padded = bytes.clone();
        padded.push(0);
        assert!(decode_step(&padded).unwrap_err().contains("after the collisions"));
        let mut huge = 12.5f64.to_ne_bytes().to_vec();
        huge.extend_from_slice(&0u32.to_ne_bytes());
        huge.extend_from_slice(&u32::MAX.to_ne_bytes());
        assert!(decode_step(&huge).unwrap_err().contains("departed"));
    }
}
