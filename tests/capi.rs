//! The C ABI (`engine/capi`): the checked-in `autograsp.h` agrees with the
//! Rust declarations, and a C program (`tests/capi/capi_test.c`) built with
//! the system C compiler against `libautograsp.a` and, separately,
//! `libautograsp.so` reproduces the `tiny` fixture, gets every documented
//! status, runs the ensemble and repeats open/infer/close, under valgrind
//! too where it is installed (`AUTOGRASP_REQUIRE_VALGRIND=1` makes it
//! required). Its actions equal `autograsp infer --json`'s exactly.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::FixtureCase;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

// ---------------------------------------------------------------------------
// The header against the Rust declarations.

/// One C declaration in canonical form: tokens separated by one space.
type Decl = String;

/// Split C text into tokens: identifiers/numbers and single punctuation.
fn c_tokens(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut word = String::new();
    for ch in text.chars() {
        if ch.is_alphanumeric() || ch == '_' {
            word.push(ch);
            continue;
        }
        if !word.is_empty() {
            out.push(std::mem::take(&mut word));
        }
        if !ch.is_whitespace() {
            out.push(ch.to_string());
        }
    }
    if !word.is_empty() {
        out.push(word);
    }
    out
}

/// The header's declarations, comments and preprocessor lines removed,
/// `extern "C" {` guards dropped, each declaration canonicalised.
fn header_decls(header: &str) -> Vec<Decl> {
    let mut text = String::new();
    let mut rest = header;
    while let Some(i) = rest.find("/*") {
        text.push_str(&rest[..i]);
        let end = rest[i..].find("*/").expect("closed comment") + i + 2;
        rest = &rest[end..];
    }
    text.push_str(rest);
    let text: String = text
        .lines()
        .map(|l| l.split("//").next().unwrap())
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter(|l| !matches!(l.trim(), "extern \"C\" {" | "}"))
        .collect::<Vec<_>>()
        .join("\n");
    // Declarations end with `;` at brace depth 0.
    let mut decls = Vec::new();
    let mut depth = 0i32;
    let mut cur = String::new();
    for ch in text.chars() {
        cur.push(ch);
        match ch {
            '{' => depth += 1,
            '}' => depth -= 1,
            ';' if depth == 0 => decls.push(canonical(&std::mem::take(&mut cur))),
            _ => {}
        }
    }
    assert!(cur.trim().is_empty(), "trailing text in header: {cur:?}");
    decls
}

/// Tokens joined by spaces, `(void)` as `( )`, struct field lists with one
/// field per declarator (`uint32_t a, b;` as `uint32_t a ; uint32_t b ;`)
/// and enum lists without a trailing comma.
fn canonical(decl: &str) -> Decl {
    let mut t = c_tokens(decl);
    if let Some(i) = t.windows(3).position(|w| w == ["(", "void", ")"]) {
        t.remove(i + 1);
    }
    if let Some(i) = t.windows(2).position(|w| w == [",", "}"]) {
        t.remove(i);
    }
    // Expand `T a, b, c;` inside a struct body.
    if t.first().map(String::as_str) == Some("typedef")
        && t.get(1).map(String::as_str) == Some("struct")
        && let (Some(open), Some(close)) = (
            t.iter().position(|x| x == "{"),
            t.iter().position(|x| x == "}"),
        )
    {
        let body = &t[open + 1..close];
        let mut fields = Vec::new();
        for field in body.split(|x| x == ";").filter(|f| !f.is_empty()) {
            let parts: Vec<&[String]> = field.split(|x| x == ",").collect();
            // The type is everything before the first declarator's name
            // (and its `*`s).
            let first = parts[0];
            let name_at = first.len() - 1;
            let mut ty_end = name_at;
            while ty_end > 0 && first[ty_end - 1] == "*" {
                ty_end -= 1;
            }
            let ty = &first[..ty_end];
            for (n, p) in parts.iter().enumerate() {
                let declarator = if n == 0 { &first[ty_end..] } else { p };
                fields.extend(ty.iter().cloned());
                fields.extend(declarator.iter().cloned());
                fields.push(";".to_string());
            }
        }
        let mut expanded = t[..=open].to_vec();
        expanded.extend(fields);
        expanded.extend(t[close..].iter().cloned());
        t = expanded;
    }
    t.join(" ")
}

/// The C spelling of a Rust type of the ABI.
fn c_type(ty: &syn::Type) -> String {
    match ty {
        syn::Type::Ptr(p) => {
            let inner = c_type(&p.elem);
            if p.const_token.is_some() {
                format!("const {inner} *")
            } else {
                format!("{inner} *")
            }
        }
        syn::Type::Path(p) => {
            let name = p.path.segments.last().unwrap().ident.to_string();
            match name.as_str() {
                "c_char" => "char".into(),
                "u8" => "uint8_t".into(),
                "u32" => "uint32_t".into(),
                "u64" => "uint64_t".into(),
                "usize" => "size_t".into(),
                "f32" => "float".into(),
                "bool" => "bool".into(),
                n if n.starts_with("ag_") => n.into(),
                other => panic!("type {other} has no C spelling in the ABI"),
            }
        }
        _ => panic!("unsupported type in the ABI (only paths and pointers)"),
    }
}

fn is_repr(attrs: &[syn::Attribute], what: &str) -> bool {
    attrs.iter().any(|a| {
        a.path().is_ident("repr") && {
            let mut found = false;
            let _ = a.parse_nested_meta(|m| {
                found |= m.path.is_ident(what);
                Ok(())
            });
            found
        }
    })
}

fn int_value(expr: &syn::Expr) -> u64 {
    match expr {
        syn::Expr::Call(c) => int_value(&c.args[0]),
        syn::Expr::Lit(syn::ExprLit {
            lit: syn::Lit::Int(i),
            ..
        }) => i.base10_parse().unwrap(),
        _ => panic!("unsupported constant expression"),
    }
}

/// The declarations the Rust source defines, in the header's canonical
/// form and source order: enums (transparent newtypes with constants),
/// `repr(C)` structs, opaque handles and `extern "C"` functions.
fn rust_decls(src: &str) -> Vec<Decl> {
    let file = syn::parse_file(src).expect("capi source parses");
    let mut decls = Vec::new();
    let consts_of = |name: &str| -> Vec<(String, u64)> {
        file.items
            .iter()
            .filter_map(|i| match i {
                syn::Item::Impl(im) => Some(im),
                _ => None,
            })
            .filter(|im| matches!(&*im.self_ty, syn::Type::Path(p) if p.path.is_ident(name)))
            .flat_map(|im| im.items.iter())
            .filter_map(|it| match it {
                syn::ImplItem::Const(c) => Some((c.ident.to_string(), int_value(&c.expr))),
                _ => None,
            })
            .collect()
    };
    for item in &file.items {
        match item {
            syn::Item::Struct(s) if is_repr(&s.attrs, "transparent") => {
                let name = s.ident.to_string();
                let values: Vec<String> = consts_of(&name)
                    .iter()
                    .map(|(n, v)| format!("{n} = {v}"))
                    .collect();
                decls.push(canonical(&format!(
                    "typedef enum {name} {{ {} }} {name};",
                    values.join(", ")
                )));
            }
            syn::Item::Struct(s) if is_repr(&s.attrs, "C") => {
                let name = s.ident.to_string();
                let fields: Vec<String> = s
                    .fields
                    .iter()
                    .map(|f| {
                        format!(
                            "{} {};",
                            c_type(&f.ty),
                            f.ident.as_ref().expect("named field")
                        )
                    })
                    .collect();
                decls.push(canonical(&format!(
                    "typedef struct {name} {{ {} }} {name};",
                    fields.join(" ")
                )));
            }
            syn::Item::Struct(s) if s.ident.to_string().starts_with("ag_") => {
                let name = s.ident.to_string();
                decls.push(canonical(&format!("typedef struct {name} {name};")));
            }
            syn::Item::Fn(f) if f.sig.abi.is_some() => {
                let ret = match &f.sig.output {
                    syn::ReturnType::Default => "void".to_string(),
                    syn::ReturnType::Type(_, t) => c_type(t),
                };
                let params: Vec<String> = f
                    .sig
                    .inputs
                    .iter()
                    .map(|a| match a {
                        syn::FnArg::Typed(p) => match &*p.pat {
                            syn::Pat::Ident(id) => format!("{} {}", c_type(&p.ty), id.ident),
                            _ => panic!("parameter pattern"),
                        },
                        syn::FnArg::Receiver(_) => panic!("self in the ABI"),
                    })
                    .collect();
                decls.push(canonical(&format!(
                    "{ret} {}({});",
                    f.sig.ident,
                    params.join(", ")
                )));
            }
            _ => {}
        }
    }
    decls
}

#[test]
fn header_matches_the_rust_declarations() {
    let header = std::fs::read_to_string(repo().join("engine/capi/autograsp.h")).unwrap();
    let src = std::fs::read_to_string(repo().join("engine/capi/src/lib.rs")).unwrap();
    let (h, r) = (header_decls(&header), rust_decls(&src));
    for (i, (a, b)) in h.iter().zip(&r).enumerate() {
        assert_eq!(a, b, "declaration {i}: header vs Rust");
    }
    assert_eq!(
        h.len(),
        r.len(),
        "number of declarations: {h:#?}\nvs {r:#?}"
    );
    // The binding ABI (issue 9), spot-checked literally.
    for expected in [
        "typedef enum ag_status { AG_OK = 0 , AG_ERR_ARGUMENT = 1 , AG_ERR_CHECKPOINT = 2 , AG_ERR_DEVICE = 3 , AG_ERR_INPUT = 4 , AG_ERR_INFERENCE = 5 , AG_ERR_INTERNAL = 6 , AG_ERR_EMPTY = 7 , AG_ERR_HANDLE = 8 , AG_ERR_BUSY = 9 } ag_status ;",
        "ag_status ag_policy_close ( ag_policy * policy ) ;",
        "ag_status ag_ensemble_free ( ag_ensemble * ensemble ) ;",
        "typedef struct ag_options { ag_device device ; const char * adapter ; uint32_t cpu_threads ; bool force_f32 ; const char * cpu_isa ; } ag_options ;",
        "size_t ag_policy_device ( const ag_policy * policy , char * buf , size_t buf_len ) ;",
    ] {
        assert!(h.iter().any(|d| d == expected), "header lacks {expected}");
    }
}

/// The header's `AG_MAX_CPU_THREADS` is the engine's limit.
#[test]
fn header_documents_the_cpu_threads_limit() {
    let header = std::fs::read_to_string(repo().join("engine/capi/autograsp.h")).unwrap();
    let define = format!(
        "#define AG_MAX_CPU_THREADS {}",
        autograsp_engine::MAX_CPU_THREADS
    );
    assert!(header.contains(&define), "header lacks {define}");
}

#[test]
fn header_check_catches_a_disagreement() {
    let header = std::fs::read_to_string(repo().join("engine/capi/autograsp.h")).unwrap();
    let src = std::fs::read_to_string(repo().join("engine/capi/src/lib.rs")).unwrap();
    let r = rust_decls(&src);
    for (from, to) in [
        ("AG_ERR_BUSY = 9", "AG_ERR_BUSY = 10"),
        (
            "uint32_t cpu_threads; /* 0 = all cores; at most AG_MAX_CPU_THREADS (1024) */\n  bool force_f32;",
            "bool force_f32;\n  uint32_t cpu_threads;",
        ),
        ("size_t frame_len", "uint32_t frame_len"),
    ] {
        assert!(header.contains(from), "{from}");
        let changed = header.replace(from, to);
        assert_ne!(
            header_decls(&changed),
            r,
            "the change {from:?} → {to:?} goes unnoticed"
        );
    }
}

/// The sizes and offsets of the ABI's structs as Rust lays them out,
/// asserted by the C compiler against the header.
#[test]
fn c_compiler_agrees_on_the_layout() {
    use autograsp::{ag_config, ag_device, ag_options, ag_status};
    use std::mem::{align_of, offset_of, size_of};
    let mut c = String::from("#include \"autograsp.h\"\n");
    let mut check = |expr: String, value: usize| {
        c.push_str(&format!("_Static_assert({expr} == {value}, \"{expr}\");\n"));
    };
    check("sizeof(ag_status)".into(), size_of::<ag_status>());
    check("sizeof(ag_device)".into(), size_of::<ag_device>());
    check("sizeof(ag_options)".into(), size_of::<ag_options>());
    check("_Alignof(ag_options)".into(), align_of::<ag_options>());
    check(
        "offsetof(ag_options, device)".into(),
        offset_of!(ag_options, device),
    );
    check(
        "offsetof(ag_options, adapter)".into(),
        offset_of!(ag_options, adapter),
    );
    check(
        "offsetof(ag_options, cpu_threads)".into(),
        offset_of!(ag_options, cpu_threads),
    );
    check(
        "offsetof(ag_options, force_f32)".into(),
        offset_of!(ag_options, force_f32),
    );
    check(
        "offsetof(ag_options, cpu_isa)".into(),
        offset_of!(ag_options, cpu_isa),
    );
    check("sizeof(ag_config)".into(), size_of::<ag_config>());
    for (i, f) in [
        "image_height",
        "image_width",
        "history",
        "chunk",
        "latent_dim",
        "joints",
        "forces",
    ]
    .iter()
    .enumerate()
    {
        check(format!("offsetof(ag_config, {f})"), 4 * i);
    }
    check("sizeof(bool)".into(), size_of::<bool>());
    check("sizeof(size_t)".into(), size_of::<usize>());
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("layout.c");
    std::fs::write(&file, c).unwrap();
    let o = Command::new("cc")
        .args(["-std=c11", "-Wall", "-Werror", "-fsyntax-only", "-I"])
        .arg(repo().join("engine/capi"))
        .arg(&file)
        .output()
        .expect("the system C compiler `cc` runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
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

/// Compile the C program against `lib` (`-l:`-style full path for the
/// static library; `-L`/rpath for the shared one).
fn compile(out: &Path, lib: &Path, shared: bool) {
    let mut cc = Command::new("cc");
    cc.args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-g", "-O1", "-I"])
        .arg(repo().join("engine/capi"))
        .arg(repo().join("tests/capi/capi_test.c"))
        .arg("-o")
        .arg(out);
    if shared {
        let dir = lib.parent().unwrap();
        let name = lib.file_name().unwrap().to_str().unwrap();
        cc.arg("-L")
            .arg(dir)
            .arg(format!("-l:{name}"))
            .arg(format!("-Wl,-rpath,{}", dir.display()))
            .args(["-lpthread", "-lm"]);
    } else {
        // What `cargo rustc -p autograsp-capi --crate-type staticlib --
        // --print native-static-libs` lists on Linux (README).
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
    let o = cc.output().expect("the system C compiler `cc` runs");
    assert!(
        o.status.success(),
        "cc failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Run the C program built against `lib`. `LD_LIBRARY_PATH` names only
/// `lib`'s folder: cargo's own (which the test inherits) lists
/// `target/debug` too, where `cargo build` leaves an uplifted
/// `libautograsp.so` that may be older than the one under test, and it
/// would take precedence over the program's run path.
fn run_c(program: &Path, lib: &Path, ckpt: &Path, dir: &Path, repeats: &str, valgrind: bool) {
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
    cmd.arg(ckpt).arg(dir).arg(repeats);
    cmd.env(
        "LD_LIBRARY_PATH",
        lib.parent().expect("a library in a folder"),
    );
    if valgrind {
        // Loading a Vulkan driver under valgrind takes minutes and is not
        // this library's code: the valgrind run stays on the CPU.
        cmd.arg("no-gpu-probe");
    }
    let o = cmd.output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    eprintln!("{out}");
    assert!(
        o.status.success(),
        "{} (valgrind: {valgrind}) exited {:?}:\n{out}\n{err}",
        program.display(),
        o.status.code()
    );
    assert!(out.contains("all checks passed"), "{out}");
    assert!(
        !out.contains("without the `gpu` feature"),
        "{} is a CPU-only build (stale?); this test links the default, GPU-enabled one:\n{out}",
        program.display()
    );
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

#[test]
fn c_program_against_static_and_shared_libraries() {
    let case = FixtureCase::load("tiny");
    let dir = tempfile::tempdir().unwrap();
    let (png, proprio, latent) = write_inputs(dir.path(), &case);
    let cli = cli_actions(&case.checkpoint, &png, &proprio, &latent);
    let valgrind = valgrind_available();
    for (kind, shared) in [(".a", false), (".so", true)] {
        let lib = library(kind);
        eprintln!("linking {}", lib.display());
        let program = dir
            .path()
            .join(format!("capi_test{}", kind.replace('.', "_")));
        compile(&program, &lib, shared);
        let _ = std::fs::remove_file(dir.path().join("actions.bin"));
        run_c(&program, &lib, &case.checkpoint, dir.path(), "100", false);
        let got: Vec<f32> = std::fs::read(dir.path().join("actions.bin"))
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(got, cli, "{kind}: C ABI actions = `infer --json` actions");
        if valgrind && !shared {
            // Small: the tiny model on the CPU, two repeats (about two
            // minutes on two busy cores).
            run_c(&program, &lib, &case.checkpoint, dir.path(), "2", true);
        }
    }
}
