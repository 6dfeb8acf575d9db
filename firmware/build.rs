//! Puts the memory map of the chosen machine on the linker's search path as `memory.x`, which
//! cortex-m-rt's `link.x` includes: the STM32H743 map by default, QEMU's mps2-an500 map with the
//! `qemu` feature.

use std::{env, fs, path::PathBuf};

fn main() {
    let memory = if env::var_os("CARGO_FEATURE_QEMU").is_some() { "memory/mps2-an500.x" } else { "memory/stm32h743.x" };
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    fs::copy(memory, out.join("memory.x")).expect("copy the memory map to OUT_DIR");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed={memory}");
    println!("cargo:rerun-if-changed=build.rs");
}
