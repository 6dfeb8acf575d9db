//! Firmware image of the roadside unit for a Cortex-M7 (STM32H743-like: 2 MiB flash, 128 KiB
//! DTCM; see memory/stm32h743.x).
//!
//! It links the whole tick path of [`rsu_runtime`] with the weights baked into flash: COBS frame
//! decoding, the tracking table, the typed graph build, the native RGCN actor
//! ([`NativeActor`] over [`EMBEDDED_WEIGHTS`]), the safety shield and advisory encoding. Its
//! purpose is to measure flash, static RAM and stack on the real target, so it runs the loop on
//! something real: a synthetic scene ([`scene`]) is written into a loopback link ([`loopback`]) and
//! the RSU ticks on it, round after round, forever.
//!
//! Board support is deliberately absent. On a board, a BSP supplies the UART (anything with
//! embedded-io `Read + ReadReady + Write`) in place of [`Loopback`], configures the clock tree and
//! passes the real core frequency in place of [`CORE_CLOCK_HZ`].
//!
//! With the `qemu` feature the image runs under `qemu-system-arm -machine mps2-an500` (a
//! Cortex-M7 with FPU), and after [`QEMU_ROUNDS`] rounds prints the RSU's counters and the stack's
//! high-water mark over semihosting and exits.
#![no_std]
#![no_main]
#![deny(missing_docs)]
// The only `unsafe` of this crate is in the `qemu` feature's probes (src/qemu.rs).
#![deny(unsafe_code)]

mod clock;
mod loopback;
#[cfg(feature = "qemu")]
mod qemu;
mod scene;

use cortex_m::delay::Delay;
use cortex_m_rt::entry;
use panic_halt as _;
use rsu_runtime::auth::KeySet;
use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use rsu_runtime::rsu::{Clock, Rsu, RsuConfig};

#[cfg(not(feature = "qemu"))]
use crate::clock::CycleCounter;
use crate::clock::TickClock;
use crate::loopback::Loopback;
use crate::scene::Scene;

/// Core clock, Hz. Without a BSP nothing touches the clock tree, so the STM32H743 runs from its
/// 64 MHz HSI out of reset; QEMU's mps2-an500 clocks the core (and SysTick) at 25 MHz.
#[cfg(not(feature = "qemu"))]
pub const CORE_CLOCK_HZ: u32 = 64_000_000;
/// Core clock, Hz. Without a BSP nothing touches the clock tree, so the STM32H743 runs from its
/// 64 MHz HSI out of reset; QEMU's mps2-an500 clocks the core (and SysTick) at 25 MHz.
#[cfg(feature = "qemu")]
pub const CORE_CLOCK_HZ: u32 = 25_000_000;

/// Vehicles the RSU tracks (reports kept); the nearest [`N_MAX`] of them are controlled.
pub const TRACKED: usize = 64;
/// Loopback capacity, bytes: one round's reports plus one tick's advisories, with room to spare.
pub const LINK_BYTES: usize = 8 * 1024;
/// Ticks per scene round (one round = one burst of reports from every vehicle).
pub const TICKS_PER_ROUND: u64 = 2;
/// The ω presets an operator may select.
pub const PRESETS: [f32; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];
/// Rounds run under QEMU before the report.
#[cfg(feature = "qemu")]
pub const QEMU_ROUNDS: u64 = 5;

/// The policy: the native RGCN over the weights in flash.
type Actor = NativeActor<'static, N_MAX>;
/// The roadside unit as deployed: 32 controlled vehicles, every ordered pair an edge, 64 tracked.
type RoadsideUnit = Rsu<'static, Actor, N_MAX, E_MAX, TRACKED>;

/// What the loop runs on, all in static storage.
struct App {
    rsu: &'static mut RoadsideUnit,
    scene: &'static mut Scene,
    link: &'static mut Loopback<LINK_BYTES>,
}

/// Builds the map, the scene, the link and the RSU in static storage (.bss), none of it on the
/// stack for good.
///
/// `singleton!` is cortex-m's safe wrapper for this: a `static mut MaybeUninit<T>` plus a taken
/// flag, written once inside a critical section, handing out the only `&'static mut` to it (`None`
/// on a second call; each runs once). Each constructor is its own non-inlined function, so their
/// temporaries (the scene's path geometry alone is over 13 KiB) share one stretch of stack
/// in turn and are gone before the loop starts, instead of adding up in `main`'s frame forever.
fn init() -> Option<App> {
    let map = init_map()?;
    // Blank or short key material stops the unit: it must not run under a known key.
    let keys = KeySet::from_bytes(KEYS).ok()?;
    Some(App { scene: init_scene(keys.clone())?, link: init_link()?, rsu: init_rsu(map, keys)? })
}

/// The paper's intersection as postcard (written by build.rs): in the field the map is data too,
/// configured per junction rather than compiled in as geometry.
static PAPER_MAP: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/paper.map"));

/// The RSU's keys (written by build.rs from `RSU_KEY_FILE`, or fresh per build): configuration, not
/// source. On a board they would be read from a provisioned flash sector.
static KEYS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/rsu.keys"));

#[inline(never)]
fn init_map() -> Option<&'static IntersectionMap> {
    let map = IntersectionMap::from_postcard(PAPER_MAP).ok()?;
    cortex_m::singleton!(: IntersectionMap = map).map(|map| &*map)
}

#[inline(never)]
fn init_scene(keys: KeySet) -> Option<&'static mut Scene> {
    cortex_m::singleton!(: Scene = Scene::paper(keys))
}

#[inline(never)]
fn init_link() -> Option<&'static mut Loopback<LINK_BYTES>> {
    cortex_m::singleton!(: Loopback<LINK_BYTES> = Loopback::new())
}

#[inline(never)]
#[expect(clippy::mut_from_ref, reason = "the `&mut` is the singleton's static, not a reborrow of `map`")]
fn init_rsu(map: &'static IntersectionMap, keys: KeySet) -> Option<&'static mut RoadsideUnit> {
    let policy = NativeActor::new(EMBEDDED_WEIGHTS.view());
    // Replay state in RAM only (`Rsu::new`): QEMU's mps2-an500 has no flash to write. On the board,
    // `Rsu::with_store` with a `StateStore` over a flash sector keeps the operator's sequence across resets.
    cortex_m::singleton!(: RoadsideUnit = Rsu::new(map, policy, RsuConfig::default(), &PRESETS, keys))
}

#[entry]
fn main() -> ! {
    // `take` returns `Some` exactly once; this is that once.
    let Some(core) = cortex_m::Peripherals::take() else { halt() };
    let mut delay = Delay::new(core.SYST, CORE_CLOCK_HZ);
    #[cfg(not(feature = "qemu"))]
    let counter = CycleCounter::start(core.DCB, core.DWT);
    #[cfg(feature = "qemu")]
    let counter = qemu::FpgaCounter;
    let mut clock = TickClock::new(counter, CORE_CLOCK_HZ);

    let Some(App { rsu, scene, link }) = init() else { halt() };
    #[cfg(feature = "qemu")]
    let init_stack = qemu::repaint_free_stack();

    let mut link_errors: u32 = 0;
    let mut round: u64 = 0;
    loop {
        // The radios deliver this period's reports; then the RSU runs its ticks on them. A full
        // loopback fails only the tick that hit it (counted), as a dead UART would.
        let now = clock.now_ms();
        if scene.transmit(link, now).is_err() {
            link_errors += 1;
        }
        if rsu.run(link, &mut delay, &mut clock, Some(TICKS_PER_ROUND)).is_err() {
            link_errors += 1;
        }
        round = round.wrapping_add(1);
        // Keep the results observable, so no optimiser may drop the work that produced them.
        core::hint::black_box((rsu.stats(), link_errors, round));

        #[cfg(feature = "qemu")]
        if round == QEMU_ROUNDS {
            qemu::report(rsu.stats(), link_errors, clock.now_ms(), init_stack);
        }
    }
}

/// Stops here for good (sleeping between interrupts).
fn halt() -> ! {
    loop {
        cortex_m::asm::wfi();
    }
}
