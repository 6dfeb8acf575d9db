//! Fingerprints the code that decides what a closed-loop run measures (this crate's and the runtime's sources
//! and the scenario files), so that `eval` reuses a finished job only when it was run by the same code: a job
//! file written before a shield change must be rerun, not silently pooled with new results.

use std::path::{Path, PathBuf};

const INPUTS: [&str; 3] = ["src", "scenarios", "../rsu-runtime/src"];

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

/// Feature `libsumo`: the C++ shim (`csrc/libsumo_shim.cpp`) compiled against the eclipse-sumo wheel's headers
/// and linked to its `libsumocpp.so`, with that library's folder as the binaries' run path.
#[cfg(feature = "libsumo")]
mod libsumo {
    use std::path::{Path, PathBuf};

    /// `$SUMO_HOME` if it has the headers, else the project venv's wheel (what `scripts/setup.sh` installs).
    fn sumo_home() -> Result<PathBuf, String> {
        println!("cargo:rerun-if-env-changed=SUMO_HOME");
        let has_headers = |home: &Path| home.join("include/libsumo/libsumo.h").is_file();
        if let Some(home) = std::env::var_os("SUMO_HOME").map(PathBuf::from)
            && has_headers(&home)
        {
            return Ok(home);
        }
        let lib = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/lib");
        let wheels = std::fs::read_dir(&lib).into_iter().flatten().flatten();
        let found = wheels.map(|python| python.path().join("site-packages/sumo")).find(|home| has_headers(home));
        found.ok_or_else(|| {
            format!(
                "feature `libsumo`: no SUMO with libsumo headers: neither $SUMO_HOME nor {}/python*/site-packages/sumo \
                 has include/libsumo/libsumo.h (run scripts/setup.sh, or set SUMO_HOME to an eclipse-sumo install)",
                lib.display()
            )
        })
    }

    pub fn build() {
        let home = match sumo_home() {
            Ok(home) => home,
            Err(e) => panic!("{e}"),
        };
        let home = home.canonicalize().unwrap_or(home);
        println!("cargo:rerun-if-changed=csrc/libsumo_shim.cpp");
        cc::Build::new()
            .cpp(true)
            .std("c++17")
            .file("csrc/libsumo_shim.cpp")
            .include(home.join("include"))
            .warnings(true)
            .compile("rsu_libsumo_shim");
        let lib = home.join("lib64");
        println!("cargo:rustc-link-search=native={}", lib.display());
        println!("cargo:rustc-link-lib=dylib=sumocpp");
        // The wheel's library is found at run time where it was at build time (no LD_LIBRARY_PATH needed).
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}

#[cfg(not(feature = "libsumo"))]
mod libsumo {
    pub fn build() {}
}
