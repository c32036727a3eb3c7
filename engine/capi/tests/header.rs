//! `autograsp.h` is what cbindgen generates from `src/lib.rs` with
//! `cbindgen.toml`: this test regenerates it and fails on any difference.
//! `AUTOGRASP_WRITE_HEADER=1` writes the generated header instead (then
//! commit it).

use std::path::PathBuf;

fn capi_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn generate() -> String {
    let dir = capi_dir();
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml"))
        .unwrap_or_else(|e| panic!("cbindgen.toml: {e}"));
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(dir.join("src/lib.rs"))
        .generate()
        .unwrap_or_else(|e| panic!("cbindgen on src/lib.rs: {e}"));
    let mut out = Vec::new();
    bindings.write(&mut out);
    String::from_utf8(out).expect("cbindgen writes UTF-8")
}

#[test]
fn the_header_is_what_cbindgen_generates() {
    let path = capi_dir().join("autograsp.h");
    let generated = generate();
    if std::env::var("AUTOGRASP_WRITE_HEADER").is_ok_and(|v| v == "1") {
        std::fs::write(&path, &generated).unwrap();
        eprintln!("wrote {}", path.display());
        return;
    }
    let checked_in =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    if checked_in != generated {
        let first = checked_in
            .lines()
            .zip(generated.lines())
            .position(|(a, b)| a != b)
            .unwrap_or_else(|| checked_in.lines().count().min(generated.lines().count()));
        panic!(
            "{} differs from what cbindgen generates from src/lib.rs, first at line {}:\n  checked in: {:?}\n  generated:  {:?}\n\
             regenerate it: AUTOGRASP_WRITE_HEADER=1 cargo test -p autograsp-capi --test header",
            path.display(),
            first + 1,
            checked_in.lines().nth(first).unwrap_or("<end of file>"),
            generated.lines().nth(first).unwrap_or("<end of file>"),
        );
    }
}
