//! The RSU's millisecond [`Clock`] over a free-running 32-bit tick counter.
//!
//! embedded-hal 1.0 has no clock trait, so rsu-runtime defines [`Clock`]. [`TickClock`] turns any
//! wrapping 32-bit counter ([`TickCounter`]) into a monotonic 64-bit millisecond clock, provided
//! it is read at least once per counter wrap (the RSU reads it twice per 100 ms tick). This image
//! counts core cycles with the Cortex-M7's DWT cycle counter ([`CycleCounter`]); a board support
//! crate could hand in a hardware timer instead. (QEMU models no DWT, so the `qemu` build counts
//! with the MPS2 board's FPGA cycle counter instead, see `qemu.rs`.)

use cortex_m::peripheral::{DCB, DWT};
use rsu_runtime::rsu::Clock;

/// A free-running counter that wraps at `2^32`.
pub trait TickCounter {
    /// The current count.
    fn ticks(&mut self) -> u32;
}

/// The DWT cycle counter (`CYCCNT`), counting core clock cycles.
#[cfg_attr(feature = "qemu", allow(dead_code))]
pub struct CycleCounter {
    _dcb: DCB,
    _dwt: DWT,
}

impl CycleCounter {
    /// Turns on tracing (`DEMCR.TRCENA`, which powers the DWT), unlocks the DWT on the M7 (whose
    /// lock access register keeps it read-only until unlocked) and starts the cycle counter.
    /// Takes the DCB and the DWT so that nothing else reconfigures them.
    #[cfg_attr(feature = "qemu", allow(dead_code))]
    pub fn start(mut dcb: DCB, mut dwt: DWT) -> Self {
        dcb.enable_trace();
        DWT::unlock();
        dwt.set_cycle_count(0);
        dwt.enable_cycle_counter();
        Self { _dcb: dcb, _dwt: dwt }
    }
}

impl TickCounter for CycleCounter {
    fn ticks(&mut self) -> u32 {
        DWT::cycle_count()
    }
}

/// A millisecond clock over a [`TickCounter`] running at `ticks_per_second`.
pub struct TickClock<C> {
    counter: C,
    ticks_per_second: u64,
    last: u32,
    total: u64,
}

impl<C: TickCounter> TickClock<C> {
    /// A clock reading 0 ms now. A `ticks_per_second` of 0 is treated as 1.
    pub fn new(mut counter: C, ticks_per_second: u32) -> Self {
        let last = counter.ticks();
        Self { counter, ticks_per_second: u64::from(ticks_per_second.max(1)), last, total: 0 }
    }

    /// Ticks since [`TickClock::new`], extended to 64 bits.
    pub fn ticks(&mut self) -> u64 {
        let now = self.counter.ticks();
        self.total += u64::from(now.wrapping_sub(self.last));
        self.last = now;
        self.total
    }
}

impl<C: TickCounter> Clock for TickClock<C> {
    fn now_ms(&mut self) -> u64 {
        let (ticks, hz) = (self.ticks(), self.ticks_per_second);
        // Seconds and the remainder apart: `ticks * 1000` would overflow after 1.2 years at 480 MHz.
        ticks / hz * 1000 + ticks % hz * 1000 / hz
    }
}
