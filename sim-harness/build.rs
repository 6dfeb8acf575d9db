//! Fingerprints the code that decides what a closed-loop run measures (this crate's, the TraCI client's and the
//! runtime's sources and the scenario files), so that `eval` reuses a finished job only when it was run by the same code: a job
//! file written before a shield change must be rerun, not silently pooled with new results.

use std::path::{Path, PathBuf};

const INPUTS: [&str; 4] = ["src", "scenarios", "../sumo-traci/src", "../rsu-runtime/src"];

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            files(&path, out);
        } else {
            out.push(path);
        }
    }
}

/// FNV-1a, 64 bit: no dependency, and collisions between two revisions of the sources do not matter here.
fn fnv1a(hash: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *hash ^= u64::from(b);
        *hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
}

fn main() {
    let mut paths = Vec::new();
    for input in INPUTS {
        println!("cargo:rerun-if-changed={input}");
        files(Path::new(input), &mut paths);
    }
    paths.sort();
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for path in &paths {
        // Names relative to this crate, so that two checkouts of one revision agree.
        fnv1a(&mut hash, path.to_string_lossy().as_bytes());
        fnv1a(&mut hash, &std::fs::read(path).unwrap_or_default());
    }
    println!("cargo:rustc-env=SIM_HARNESS_CODE_FINGERPRINT={hash:016x}");
    libsumo::build();
}

/// Feature `libsumo`: sumo-traci compiles and links the libsumo shim; this crate's binaries get the run path
/// of the wheel's `libsumocpp.so` (a link argument reaches only the targets of the package that prints it), so
/// they find it where it was at build time.
#[cfg(feature = "libsumo")]
mod libsumo {
    pub fn build() {
        let lib = std::env::var("DEP_SUMO_TRACI_LIBSUMO_SHIM_LIB64")
            .expect("sumo-traci's build script names libsumocpp.so's folder (feature `libsumo`)");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}

#[cfg(not(feature = "libsumo"))]
mod libsumo {
    pub fn build() {}
}
