//! Feature `libsumo`: the C++ shim (`csrc/libsumo_shim.cpp`) compiled against the eclipse-sumo wheel's headers
//! and linked to its `libsumocpp.so`, with that library's folder as the binaries' run path. Without the
//! feature, nothing.

fn main() {
    libsumo::build();
}

#[cfg(feature = "libsumo")]
mod libsumo {
    use std::path::{Path, PathBuf};

    /// `$SUMO_HOME` if it has the headers, else the wheel in the `.venv` beside this crate's directory (the
    /// workspace's, as `scripts/setup.sh` installs it).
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
            .compile("sumo_traci_libsumo_shim");
        let lib = home.join("lib64");
        println!("cargo:rustc-link-search=native={}", lib.display());
        println!("cargo:rustc-link-lib=dylib=sumocpp");
        // The wheel's library is found at run time where it was at build time (no LD_LIBRARY_PATH needed).
        // `rustc-link-arg` reaches only this crate's own binaries, tests and examples; a dependent crate's
        // binaries get the run path from the `lib64` metadata below (`DEP_SUMO_TRACI_LIBSUMO_SHIM_LIB64`).
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        println!("cargo:lib64={}", lib.display());
    }
}

#[cfg(not(feature = "libsumo"))]
mod libsumo {
    pub fn build() {}
}
