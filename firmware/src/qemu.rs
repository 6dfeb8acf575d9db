//! What the `qemu` feature adds for runs under `qemu-system-arm -machine mps2-an500`: a tick
//! counter QEMU actually models, the stack high-water probe, and the semihosting report.
//!
//! # Stack high-water mark
//!
//! cortex-m-rt's `paint-stack` feature fills the stack region, `_stack_end.._stack_start` (from
//! the end of static RAM to the top of RAM), with `0xCCCC_CCCC` in the reset handler, before
//! `main`. Whatever the program has pushed since has scrubbed the paint off, so the lowest word
//! that no longer holds the pattern marks the deepest the stack has been touched.
//!
//! [`repaint_free_stack`] paints the free stack again after `init`, so the loop's own peak is
//! reported apart from the one-off peak of building the map and the RSU.
//!
//! Caveat: this counts *touched* words. A frame that reserves a buffer it never writes lowers the
//! stack pointer further than the paint shows, and exceptions (none are enabled in this image)
//! would add their own frames. Budget a margin on top.
#![allow(unsafe_code)]

use cortex_m_semihosting::{debug, hprintln};
use rsu_runtime::rsu::RsuStats;

use crate::clock::TickCounter;

/// The paint of cortex-m-rt's `paint-stack`.
const PAINT: u32 = cortex_m_rt::STACK_PAINT_VALUE;

/// `COUNTER` of the MPS2 FPGA I/O block (base 0x4002_8000, offset 0x18): counts up once per
/// prescaler underflow, i.e. at the 25 MHz core clock with the reset prescale of 0.
const FPGAIO_COUNTER: usize = 0x4002_8018;

/// The MPS2 FPGA cycle counter. QEMU does not model the DWT cycle counter (`CYCCNT` reads 0), so
/// under QEMU this drives the RSU's clock instead of [`crate::clock::CycleCounter`].
pub struct FpgaCounter;

impl TickCounter for FpgaCounter {
    fn ticks(&mut self) -> u32 {
        // SAFETY: a 4-aligned read-only register of the MPS2 FPGA I/O block, present on every
        // mps2 machine of QEMU (this module is only compiled for the `qemu` feature, whose memory
        // map is mps2-an500's); reading it has no side effect.
        unsafe { core::ptr::read_volatile(FPGAIO_COUNTER as *const u32) }
    }
}

unsafe extern "C" {
    // Linker-script symbols of cortex-m-rt's link.x: only their addresses mean anything.
    static _ram_start: u32;
    static _stack_end: u32;
    static _stack_start: u32;
    static __sdata: u32;
    static __edata: u32;
    static __sbss: u32;
    static __ebss: u32;
}

/// The address of a linker symbol.
macro_rules! addr {
    ($symbol:ident) => {
        // Taking the address of an extern static reads nothing, so it needs no `unsafe`.
        (&raw const $symbol) as usize
    };
}

/// Bytes of stack touched since reset.
pub fn high_water_bytes() -> usize {
    let (bottom, top) = (addr!(_stack_end), addr!(_stack_start));
    let mut at = bottom;
    while at < top {
        // SAFETY: `at` is a 4-aligned address inside the RAM region reserved for the stack
        // (`_stack_end` is 4-aligned by link.x). Words below the deepest stack pointer belong to no
        // Rust object; the scan stops at the first scrubbed word, so it never reads live frames
        // except possibly that one word, and a volatile read of RAM has no side effect.
        let word = unsafe { core::ptr::read_volatile(at as *const u32) };
        if word != PAINT {
            break;
        }
        at += 4;
    }
    top - at
}

/// Bytes of stack touched so far (by start-up and [`crate::init`]); then paints the free stack
/// again, everything below this function's own frame, so that [`report`] measures the loop alone.
#[inline(never)]
pub fn repaint_free_stack() -> usize {
    let touched = high_water_bytes();
    let sp = cortex_m::register::msp::read() as usize;
    let mut at = addr!(_stack_end);
    while at < sp {
        // SAFETY: `_stack_end..sp` is stack below the deepest live frame (this one's): no Rust object
        // lives there, no interrupt is enabled that could push onto it, and `at` is 4-aligned RAM.
        unsafe { core::ptr::write_volatile(at as *mut u32, PAINT) };
        at += 4;
    }
    touched
}

/// Prints the counters, static RAM and the stack high-water marks (`init_stack` from
/// [`repaint_free_stack`]), then ends the QEMU run: exit status 0 when the RSU ticked, advised,
/// authenticated every report of the scene and kept its stack inside the region.
pub fn report(stats: RsuStats, link_errors: u32, now_ms: u64, init_stack: usize) -> ! {
    let data = addr!(__edata) - addr!(__sdata);
    let bss = addr!(__ebss) - addr!(__sbss);
    let stack_region = addr!(_stack_start) - addr!(_stack_end);
    let static_ram = addr!(_stack_end) - addr!(_ram_start);
    let high_water = high_water_bytes();
    hprintln!("rsu-firmware under QEMU mps2-an500, {} ms on the RSU clock", now_ms);
    hprintln!(
        "ticks {} reports {} advised {} local_planning {} rejected_frames {} auth_failures {} stale_dropped {} link_errors {}",
        stats.ticks,
        stats.reports,
        stats.advised,
        stats.local_planning,
        stats.rejected_frames,
        auth_failures(&stats),
        stats.stale_dropped,
        link_errors
    );
    hprintln!("ram: .data {} B, .bss {} B, static {} B", data, bss, static_ram);
    hprintln!(
        "stack: high-water {} B in start-up + init, {} B in the loop, of a {} B region",
        init_stack,
        high_water,
        stack_region
    );
    let ok = stats.ticks > 0
        && stats.advised > 0
        && auth_failures(&stats) == 0
        && link_errors == 0
        && high_water.max(init_stack) < stack_region;
    debug::exit(if ok { debug::EXIT_SUCCESS } else { debug::EXIT_FAILURE });
    loop {
        cortex_m::asm::wfi();
    }
}

/// Frames refused as unauthenticated, tampered, wrong-key or replayed: the scene signs everything, so 0.
fn auth_failures(stats: &RsuStats) -> u64 {
    stats.rejected_unauthenticated + stats.rejected_tampered + stats.rejected_wrong_key + stats.rejected_replayed
}
