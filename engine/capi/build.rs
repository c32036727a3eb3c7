//! The shared library's soname: `libautograsp.so.0` on Linux, the ABI's
//! generation (CHANGELOG.md). It stays while the ABI only grows (a new
//! AG_ABI_VERSION); a release that changed or removed an entry point would
//! change it, so that a host built for the old ABI is refused when it
//! loads rather than corrupted. `install.sh` installs the file as
//! `libautograsp.so.<version>` with the `libautograsp.so.0` and
//! `libautograsp.so` links.

/// The soname's number; change it with every incompatible ABI change.
const SONAME_MAJOR: u32 = 0;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var("CARGO_CFG_TARGET_OS").is_ok_and(|os| os == "linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libautograsp.so.{SONAME_MAJOR}");
    }
}
