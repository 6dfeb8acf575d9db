//! 1. Puts the memory map of the chosen machine on the linker's search path as `memory.x`, which
//!    cortex-m-rt's `link.x` includes: the STM32H743 map by default, QEMU's mps2-an500 map with the
//!    `qemu` feature.
//! 2. Writes the paper's intersection map as a postcard blob (`paper.map` in OUT_DIR), which the
//!    firmware decodes and validates at start-up, the way a deployed RSU gets its map as data. Building
//!    it from geometry on the target instead (`IntersectionMap::paper()`) peaks at ~36 KiB of stack.

use std::{env, fs, path::PathBuf};

use rsu_runtime::map::IntersectionMap;

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));

    let memory = if env::var_os("CARGO_FEATURE_QEMU").is_some() { "memory/mps2-an500.x" } else { "memory/stm32h743.x" };
    fs::copy(memory, out.join("memory.x")).expect("copy the memory map to OUT_DIR");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory");
    println!("cargo:rerun-if-changed=build.rs");

    let mut buf = [0u8; 8192];
    let map = IntersectionMap::paper().to_postcard(&mut buf).expect("the paper map fits 8 KiB of postcard");
    fs::write(out.join("paper.map"), map).expect("write paper.map to OUT_DIR");
}
