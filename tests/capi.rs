//! The C ABI (`engine/capi`), from C: the C compiler agrees with Rust on the
//! layout of every struct a host allocates (this ABI's and the 0.2.0
//! one's), and C programs built with the system C compiler run against the
//! library:
//! - `tests/capi/capi_test.c`, a host built against this `autograsp.h`,
//!   against `libautograsp.a` and, separately, `libautograsp.so`: it
//!   reproduces the `tiny` fixture, gets every documented status, sets every
//!   option, runs the ensemble and repeats open/infer/close, under valgrind
//!   too where it is installed (`AUTOGRASP_REQUIRE_VALGRIND=1` makes it
//!   required). Its actions equal `autograsp infer --json`'s exactly.
//! - `tests/capi/old_host_0_2.c`, a host built against the 0.2.0 header
//!   (`tests/capi/autograsp-0.2.0.h`), run with the new shared library (and
//!   under valgrind): the 0.2.0 entry points keep their layout.
//! - `tests/capi/newer_host.c`, built against a header one ABI version
//!   newer than the library: refused with `AG_ERR_VERSION`.
//!
//! That `autograsp.h` is what cbindgen generates is
//! `engine/capi/tests/header.rs`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::FixtureCase;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Check `asserts` (C constant expressions and their values) with the C
/// compiler against `header` (included from `include_dir`).
fn c_asserts(include_dir: &Path, header: &str, asserts: &[(String, i64)]) {
    let mut c = format!("#include <stddef.h>\n#include \"{header}\"\n");
    for (expr, value) in asserts {
        c.push_str(&format!("_Static_assert({expr} == {value}, \"{expr}\");\n"));
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("layout.c");
    std::fs::write(&file, c).unwrap();
    let o = Command::new("cc")
        .args(["-std=c11", "-Wall", "-Werror", "-fsyntax-only", "-I"])
        .arg(include_dir)
        .arg(&file)
        .output()
        .expect("the system C compiler `cc` runs");
    assert!(
        o.status.success(),
        "{header}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The sizes, offsets and constants of this ABI as Rust lays them out,
/// asserted by the C compiler against the generated header.
#[test]
fn c_compiler_agrees_on_the_layout() {
    use autograsp::{ag_config, ag_device, ag_status};
    use std::mem::{offset_of, size_of};
    let mut a: Vec<(String, i64)> = vec![
        ("sizeof(ag_status)".into(), size_of::<ag_status>() as i64),
        ("sizeof(ag_device)".into(), size_of::<ag_device>() as i64),
        ("sizeof(ag_config)".into(), size_of::<ag_config>() as i64),
        ("sizeof(bool)".into(), size_of::<bool>() as i64),
        ("sizeof(size_t)".into(), size_of::<usize>() as i64),
        ("AG_ABI_VERSION".into(), autograsp::ag_abi_version() as i64),
        (
            "AG_MAX_CPU_THREADS".into(),
            autograsp_engine::MAX_CPU_THREADS as i64,
        ),
        ("AG_ERR_BUSY".into(), ag_status::AG_ERR_BUSY as i64),
        ("AG_ERR_VERSION".into(), ag_status::AG_ERR_VERSION as i64),
        ("AG_DEVICE_AUTO".into(), autograsp::AG_DEVICE_AUTO as i64),
    ];
    let fields = [
        ("image_height", offset_of!(ag_config, image_height)),
        ("image_width", offset_of!(ag_config, image_width)),
        ("history", offset_of!(ag_config, history)),
        ("chunk", offset_of!(ag_config, chunk)),
        ("latent_dim", offset_of!(ag_config, latent_dim)),
        ("joints", offset_of!(ag_config, joints)),
        ("forces", offset_of!(ag_config, forces)),
    ];
    for (f, at) in fields {
        a.push((format!("offsetof(ag_config, {f})"), at as i64));
    }
    c_asserts(&repo().join("engine/capi"), "autograsp.h", &a);
}

/// The 0.2.0 header's `ag_options`, which `ag_options_default` and
/// `ag_policy_open` still fill and read, is laid out as the library's
/// `ag_options_v0_2`: a host built against that header keeps working.
#[test]
fn the_0_2_0_struct_keeps_its_layout() {
    use autograsp::v0_2::ag_options_v0_2 as O;
    use std::mem::{align_of, offset_of, size_of};
    let a: Vec<(String, i64)> = vec![
        ("sizeof(ag_options)".into(), size_of::<O>() as i64),
        ("_Alignof(ag_options)".into(), align_of::<O>() as i64),
        (
            "offsetof(ag_options, device)".into(),
            offset_of!(O, device) as i64,
        ),
        (
            "offsetof(ag_options, adapter)".into(),
            offset_of!(O, adapter) as i64,
        ),
        (
            "offsetof(ag_options, cpu_threads)".into(),
            offset_of!(O, cpu_threads) as i64,
        ),
        (
            "offsetof(ag_options, force_f32)".into(),
            offset_of!(O, force_f32) as i64,
        ),
        ("sizeof(((ag_options *)0)->force_f32)".into(), 1),
        (
            "offsetof(ag_options, cpu_isa)".into(),
            offset_of!(O, cpu_isa) as i64,
        ),
        ("sizeof(ag_options)".into(), 32),
    ];
    c_asserts(&repo().join("tests/capi"), "autograsp-0.2.0.h", &a);
}

// ---------------------------------------------------------------------------
// The C program.

/// The directory holding this test's build of the C libraries: cargo builds
/// the `autograsp-capi` dev-dependency (staticlib + cdylib) next to the test
/// executable, in `target/<profile>/deps`.
fn library(kind: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let deps = exe.parent().unwrap();
    let mut found: Vec<PathBuf> = std::fs::read_dir(deps)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libautograsp") && n.ends_with(kind))
        })
        .collect();
    // Several builds (features, profiles of old runs) may sit there: take
    // the newest; `run_c_program` checks it is a GPU-enabled one.
    found.sort_by_key(|p| std::fs::metadata(p).and_then(|m| m.modified()).ok());
    found
        .pop()
        .unwrap_or_else(|| panic!("no libautograsp*{kind} in {}", deps.display()))
}

/// Write the C program's inputs: the fixture frame and proprio through the
/// CLI's loaders (so they equal what `infer` reads), the latent, the
/// fixture's actions and a garbage checkpoint.
fn write_inputs(dir: &Path, case: &FixtureCase) -> (PathBuf, PathBuf, PathBuf) {
    let weights = autograsp_loaders::ModelWeights::load(&case.checkpoint).unwrap();
    let cfg = &weights.config;
    let png = common::fixtures_dir().join("tiny/frame.png");
    let frame = autograsp_loaders::frame::load_frame(&png, cfg.image_width, cfg.image_height)
        .unwrap()
        .data;
    let proprio_csv = dir.join("proprio.csv");
    let latent_csv = dir.join("latent.csv");
    std::fs::write(
        &proprio_csv,
        autograsp_loaders::csv::format_matrix(&case.proprio, cfg.proprio_width()),
    )
    .unwrap();
    std::fs::write(
        &latent_csv,
        autograsp_loaders::csv::format_matrix(&case.latent, cfg.latent_dim),
    )
    .unwrap();
    let proprio =
        autograsp_loaders::csv::read_proprio(&proprio_csv, cfg.history, cfg.proprio_width())
            .unwrap();
    let latent = autograsp_loaders::csv::read_latent(&latent_csv, cfg.latent_dim).unwrap();
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    std::fs::write(dir.join("frame.bin"), &frame).unwrap();
    std::fs::write(dir.join("proprio.bin"), bytes(&proprio)).unwrap();
    std::fs::write(dir.join("latent.bin"), bytes(&latent)).unwrap();
    std::fs::write(dir.join("expected.bin"), bytes(&case.expected("actions").1)).unwrap();
    std::fs::write(
        dir.join("garbage.safetensors"),
        b"\x10\0\0\0\0\0\0\0not json at all!",
    )
    .unwrap();
    // A FIFO with no writer: `ag_policy_open` must refuse it, not block.
    let fifo = std::ffi::CString::new(
        dir.join("pipe.safetensors")
            .into_os_string()
            .into_encoded_bytes(),
    )
    .unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o600) }, 0);
    (png, proprio_csv, latent_csv)
}

/// How a C program links the library.
enum Link<'a> {
    /// `libautograsp.a` by path, with the system libraries it needs.
    Static(&'a Path),
    /// `-lautograsp` from a folder laid out as `install.sh` does
    /// ([`shared_dir`]), with that folder as the run path.
    Shared(&'a Path),
}

/// A folder `lib` under `tmp` holding the shared library `so` as
/// `libautograsp.so` (the link name) and `libautograsp.so.0` (its soname,
/// which the linked program names and the loader looks for).
fn shared_dir(tmp: &Path, so: &Path) -> PathBuf {
    let dir = tmp.join("lib");
    std::fs::create_dir_all(&dir).unwrap();
    for name in ["libautograsp.so", "libautograsp.so.0"] {
        let link = dir.join(name);
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink(so, &link).unwrap();
    }
    dir
}

/// Compile `source` (under tests/capi) with headers from `include` into
/// `out`, linked as `link` says.
fn compile(source: &str, include: &Path, out: &Path, link: &Link) {
    let mut cc = Command::new("cc");
    cc.args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-g", "-O1", "-I"])
        .arg(include)
        .arg(repo().join("tests/capi").join(source))
        .arg("-o")
        .arg(out);
    match link {
        Link::Shared(dir) => {
            cc.arg("-L")
                .arg(dir)
                .arg("-lautograsp")
                .arg(format!("-Wl,-rpath,{}", dir.display()))
                .args(["-lpthread", "-lm"]);
        }
        Link::Static(lib) => {
            // What `cargo rustc -p autograsp-capi --crate-type staticlib --
            // --print native-static-libs` lists on Linux (install.sh writes
            // them into autograsp.pc's Libs.private).
            cc.arg(lib).args([
                "-ldl",
                "-lgcc_s",
                "-lutil",
                "-lrt",
                "-lpthread",
                "-lm",
                "-ldl",
                "-lc",
            ]);
        }
    }
    let o = cc.output().expect("the system C compiler `cc` runs");
    assert!(
        o.status.success(),
        "cc {source} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The shared libraries `program` names (readelf's NEEDED entries).
fn needed(program: &Path) -> Vec<String> {
    let o = Command::new("readelf")
        .arg("-d")
        .arg(program)
        .output()
        .expect("binutils' readelf runs (it comes with the C compiler's linker)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter(|l| l.contains("(NEEDED)"))
        .filter_map(|l| Some(l.split('[').nth(1)?.trim_end_matches(']').to_string()))
        .collect()
}

/// Run a C program (under valgrind if asked) and return its stdout; it
/// must exit 0 and print `done`. A shared build runs with `LD_LIBRARY_PATH`
/// naming only its library folder: cargo's own (which the test inherits)
/// lists `target/debug` too, where `cargo build` leaves an uplifted
/// `libautograsp.so` that may be older than the one under test, and it
/// would take precedence over the program's run path.
fn run_c(
    program: &Path,
    link: &Link,
    args: &[&std::ffi::OsStr],
    valgrind: bool,
    done: &str,
) -> String {
    let mut cmd = if valgrind {
        let mut c = Command::new("valgrind");
        c.args([
            "-q",
            "--leak-check=full",
            "--show-leak-kinds=definite",
            "--errors-for-leak-kinds=definite",
            "--error-exitcode=97",
        ])
        .arg(program);
        c
    } else {
        Command::new(program)
    };
    cmd.args(args);
    match link {
        Link::Shared(dir) => cmd.env("LD_LIBRARY_PATH", dir),
        Link::Static(_) => cmd.env_remove("LD_LIBRARY_PATH"),
    };
    let o = cmd.output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    let err = String::from_utf8_lossy(&o.stderr);
    eprintln!("{out}");
    assert!(
        o.status.success(),
        "{} (valgrind: {valgrind}) exited {:?}:\n{out}\n{err}",
        program.display(),
        o.status.code()
    );
    assert!(out.contains(done), "{out}");
    // The library itself wrote nothing: the program's stderr is empty
    // (valgrind's quiet mode prints only errors, which fail above), but for
    // Mesa's Vulkan loader, which complains when XDG_RUNTIME_DIR is unset
    // (CI sets it) while the GPU probe enumerates adapters.
    let foreign = |l: &str| l.contains("XDG_RUNTIME_DIR");
    let ours: Vec<&str> = err
        .lines()
        .filter(|l| !l.trim().is_empty() && !foreign(l))
        .collect();
    assert!(ours.is_empty(), "unexpected stderr: {err}");
    out
}

/// Run `capi_test` (built against `link`) on the fixture in `dir`.
fn run_capi_test(
    program: &Path,
    link: &Link,
    ckpt: &Path,
    dir: &Path,
    repeats: &str,
    valgrind: bool,
) {
    let mut args = vec![ckpt.as_os_str(), dir.as_os_str(), repeats.as_ref()];
    if valgrind {
        // Loading a Vulkan driver under valgrind takes minutes and is not
        // this library's code: the valgrind run stays on the CPU.
        args.push("no-gpu-probe".as_ref());
    }
    let out = run_c(program, link, &args, valgrind, "all checks passed");
    assert!(
        !out.contains("without the `gpu` feature"),
        "{} is a CPU-only build (stale?); this test links the default, GPU-enabled one:\n{out}",
        program.display()
    );
}

fn valgrind_available() -> bool {
    let required = std::env::var("AUTOGRASP_REQUIRE_VALGRIND").is_ok_and(|v| v.trim() == "1");
    let found = Command::new("valgrind")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        found || !required,
        "AUTOGRASP_REQUIRE_VALGRIND=1 but valgrind is not on PATH"
    );
    if !found {
        eprintln!("SKIPPED the valgrind run: valgrind is not on PATH");
    }
    found
}

/// The actions `autograsp infer --json --device cpu` prints for these files.
fn cli_actions(ckpt: &Path, png: &Path, proprio: &Path, latent: &Path) -> Vec<f32> {
    let o = Command::new(env!("CARGO_BIN_EXE_autograsp"))
        .args(["infer", "--json", "--device", "cpu", "--checkpoint"])
        .arg(ckpt)
        .arg("--image")
        .arg(png)
        .arg("--proprio")
        .arg(proprio)
        .arg("--latent")
        .arg(latent)
        .env("AUTOGRASP_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter())
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn read_f32s(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

#[test]
fn c_program_against_static_and_shared_libraries() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let (png, proprio, latent) = write_inputs(dir.path(), &case);
    let cli = cli_actions(&case.checkpoint, &png, &proprio, &latent);
    let valgrind = valgrind_available();
    let include = repo().join("engine/capi");
    let a = library(".a");
    let so = library(".so");
    let lib_dir = shared_dir(dir.path(), &so);
    for (kind, link) in [(".a", Link::Static(&a)), (".so", Link::Shared(&lib_dir))] {
        eprintln!("linking {kind}");
        let program = dir
            .path()
            .join(format!("capi_test{}", kind.replace('.', "_")));
        compile("capi_test.c", &include, &program, &link);
        if let Link::Shared(_) = link {
            // The program names the soname, not the file it was linked with.
            assert!(
                needed(&program).contains(&"libautograsp.so.0".to_string()),
                "{:?}",
                needed(&program)
            );
        }
        let _ = std::fs::remove_file(dir.path().join("actions.bin"));
        run_capi_test(&program, &link, &case.checkpoint, dir.path(), "100", false);
        let got = read_f32s(&dir.path().join("actions.bin"));
        assert_eq!(got, cli, "{kind}: C ABI actions = `infer --json` actions");
        if valgrind && matches!(link, Link::Static(_)) {
            // Small: the tiny model on the CPU, two repeats (about two
            // minutes on two busy cores).
            run_capi_test(&program, &link, &case.checkpoint, dir.path(), "2", true);
        }
    }
}

/// A host built against the 0.2.0 header (caller-allocated `ag_options`,
/// `ag_options_default`, `ag_policy_open`), run with this shared library as
/// an updated library would be: it works, and valgrind sees no access past
/// its 32-byte struct.
#[test]
fn a_host_built_against_the_0_2_0_header_keeps_working() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    write_inputs(dir.path(), &case);
    let lib_dir = shared_dir(dir.path(), &library(".so"));
    let link = Link::Shared(&lib_dir);
    let program = dir.path().join("old_host_0_2");
    compile(
        "old_host_0_2.c",
        &repo().join("tests/capi"),
        &program,
        &link,
    );
    let args = [case.checkpoint.as_os_str(), dir.path().as_os_str()];
    let out = run_c(
        &program,
        &link,
        &args,
        false,
        "0.2.0 host: all checks passed",
    );
    assert!(
        out.contains(&format!("library autograsp {}", autograsp_capi_version())),
        "{out}"
    );
    assert_eq!(
        read_f32s(&dir.path().join("actions_0_2.bin")).len(),
        case.expected("actions").1.len()
    );
    if valgrind_available() {
        run_c(
            &program,
            &link,
            &args,
            true,
            "0.2.0 host: all checks passed",
        );
    }
}

/// The library's version string.
fn autograsp_capi_version() -> String {
    // SAFETY: ag_version returns a static NUL-terminated string.
    unsafe { std::ffi::CStr::from_ptr(autograsp::ag_version()) }
        .to_string_lossy()
        .into_owned()
}

/// A host built against a header one ABI version newer than this library
/// (as the next release's would be) is refused by `ag_policy_load` with
/// `AG_ERR_VERSION`, never run on options it does not know.
#[test]
fn a_host_built_against_a_newer_header_is_refused() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let header = std::fs::read_to_string(repo().join("engine/capi/autograsp.h")).unwrap();
    let current = format!("#define AG_ABI_VERSION {}\n", autograsp::AG_ABI_VERSION);
    assert!(header.contains(&current), "the header defines {current}");
    let newer = header.replace(
        &current,
        &format!("#define AG_ABI_VERSION {}\n", autograsp::AG_ABI_VERSION + 1),
    );
    let include = dir.path().join("include");
    std::fs::create_dir_all(&include).unwrap();
    std::fs::write(include.join("autograsp.h"), newer).unwrap();
    let lib_dir = shared_dir(dir.path(), &library(".so"));
    let link = Link::Shared(&lib_dir);
    let program = dir.path().join("newer_host");
    compile("newer_host.c", &include, &program, &link);
    let out = run_c(
        &program,
        &link,
        &[case.checkpoint.as_os_str()],
        false,
        "refused as expected",
    );
    assert!(
        out.contains(&format!(
            "built against autograsp.h ABI version {}",
            autograsp::AG_ABI_VERSION + 1
        )),
        "{out}"
    );
}
