//! 1. Puts the memory map of the chosen machine on the linker's search path as `memory.x`, which
//!    cortex-m-rt's `link.x` includes: the STM32H743 map by default, QEMU's mps2-an500 map with the
//!    `qemu` feature.
//! 2. Writes the paper's intersection map as a postcard blob (`paper.map` in OUT_DIR), which the
//!    firmware decodes and validates at start-up, the way a deployed RSU gets its map as data. Building
//!    it from geometry on the target instead (`IntersectionMap::paper()`) peaks at ~36 KiB of stack.
//! 3. Writes the RSU's key set (`rsu.keys` in OUT_DIR, 64 bytes: master key, operator key): the file
//!    named by `RSU_KEY_FILE` if set, else fresh random keys for this build. No key is in the source;
//!    on a board the keys come from a provisioned flash sector or secure element instead.

use std::{env, fs, path::PathBuf};

use rsu_runtime::auth::KEY_FILE_LEN;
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

    println!("cargo:rerun-if-env-changed=RSU_KEY_FILE");
    let keys = match env::var_os("RSU_KEY_FILE") {
        Some(path) => {
            println!("cargo:rerun-if-changed={}", PathBuf::from(&path).display());
            let keys = fs::read(&path).expect("read RSU_KEY_FILE");
            assert_eq!(keys.len(), KEY_FILE_LEN, "RSU_KEY_FILE must hold {KEY_FILE_LEN} bytes");
            keys
        }
        None => random_keys(),
    };
    fs::write(out.join("rsu.keys"), keys).expect("write rsu.keys to OUT_DIR");
}

/// 64 random bytes from the standard library's OS-seeded hasher keys (no `rand` in a build script).
fn random_keys() -> Vec<u8> {
    use std::hash::{BuildHasher, Hasher};
    let state = std::collections::hash_map::RandomState::new();
    (0..KEY_FILE_LEN / 8)
        .flat_map(|i| {
            let mut hasher = state.build_hasher();
            hasher.write_usize(i);
            hasher.finish().to_le_bytes()
        })
        .collect()
}
