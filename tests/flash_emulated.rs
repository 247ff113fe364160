//! The NVRTC flash kernels (trainer/src/model/kernels/flash.cu, the CUDA C the cuda build
//! compiles at run time under HYWORLD_FLASH_NVRTC) run on the host:
//! tests/reference/flash_emulated.cpp includes the kernels' own source, runs each CUDA thread of
//! a cube as a host thread and carries out its warp instructions (mma.sync, ldmatrix, shuffles)
//! from the PTX ISA's fragment layouts, then checks the forward's o and lse, the backward's D
//! and dq, dk, dv against an f64 reference at shapes with partial tiles, 1/2/4 query heads per
//! key/value head, key padding, the action expert's block mask, rows with no visible key (in one
//! tile or in all) and head dims 64 and 128. What only a GPU can check is whether the hardware's
//! layouts are the documented ones (`bench kernels` on cuda).

use std::process::Command;

use trainer::model::kernels::flash_plan::{NVRTC_HEAD_DIMS, NvrtcRows};

/// Builds the emulation with flash.cu compiled at `rows` per cube, runs it and checks its report.
fn emulate(rows: [NvrtcRows; 2], tag: &str) {
    // The block the emulated kernels share: the most any takes, as the launches size it.
    let shared = NVRTC_HEAD_DIMS.iter().zip(rows).map(|(&d, r)| r.shared_bytes(d).max()).max().unwrap_or(0);
    let root = env!("CARGO_MANIFEST_DIR");
    let exe = std::env::temp_dir().join(format!("hyworld-flash-emulated-{tag}-{}", std::process::id()));
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".into());
    let built = Command::new(&cxx)
        .args(["-std=c++20", "-O2", "-pthread", "-fno-strict-aliasing", "-Wall", "-Wno-unknown-pragmas", "-Werror"])
        .args(NvrtcRows::defines_of(rows))
        .arg(format!("-DFLASH_SHARED_BYTES={shared}"))
        .arg(format!("{root}/tests/reference/flash_emulated.cpp"))
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("start {cxx} (ops/test.sh installs g++): {e}"));
    assert!(built.status.success(), "{cxx} failed:\n{}", String::from_utf8_lossy(&built.stderr));
    let ran = Command::new(&exe).output().expect("run the emulated kernels");
    let _ = std::fs::remove_file(&exe);
    let report = String::from_utf8_lossy(&ran.stdout);
    println!("{tag}:\n{report}");
    assert!(
        ran.status.success(),
        "{tag}: a case exceeded its bound:\n{report}{}",
        String::from_utf8_lossy(&ran.stderr)
    );
    // Six cases, each with all six errors: a run that checked nothing does not pass.
    let full = |l: &&str| [" o ", " lse ", " delta ", " dq ", " dk ", " dv "].iter().all(|k| l.contains(k));
    assert_eq!(report.lines().filter(full).count(), 6, "{tag}: {report}");
}

#[test]
fn the_nvrtc_flash_kernels_match_the_f64_reference_on_emulated_warps() {
    // The kernels' rows per cube as the cuda build compiles them.
    emulate(NVRTC_HEAD_DIMS.map(NvrtcRows::for_head_dim), "built");
}

#[test]
fn the_two_slice_forms_hyworld_flash_rows_can_choose_match_it_too() {
    // 128 rows a cube everywhere: two 16-row slices a warp in the forward and dQ kernels.
    emulate([NvrtcRows { forward: 128, dq: 128 }; 2], "two-slice");
}
