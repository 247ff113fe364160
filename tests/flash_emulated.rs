//! The NVRTC flash kernels (trainer/src/model/kernels/flash.cu, the CUDA C the cuda build
//! compiles at run time under HYWORLD_FLASH_NVRTC) run on the host:
//! tests/reference/flash_emulated.cpp includes the kernels' own source, runs each CUDA thread of
//! a cube as a host thread and carries out its warp instructions (mma.sync, ldmatrix, shuffles)
//! from the PTX ISA's fragment layouts, then checks the forward's o and lse and the backward's
//! dq, dk, dv against an f64 reference at shapes with partial tiles, 1/2/4 query heads per
//! key/value head, key padding, the action expert's block mask and head dims 64 and 128. What
//! only a GPU can check is whether the hardware's layouts are the documented ones (`bench
//! kernels` on cuda).

use std::process::Command;

#[test]
fn the_nvrtc_flash_kernels_match_the_f64_reference_on_emulated_warps() {
    let root = env!("CARGO_MANIFEST_DIR");
    let exe = std::env::temp_dir().join(format!("hyworld-flash-emulated-{}", std::process::id()));
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "g++".into());
    let built = Command::new(&cxx)
        .args(["-std=c++20", "-O2", "-pthread", "-fno-strict-aliasing", "-Wall", "-Wno-unknown-pragmas", "-Werror"])
        .arg(format!("{root}/tests/reference/flash_emulated.cpp"))
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("start {cxx} (ops/test.sh installs g++): {e}"));
    assert!(built.status.success(), "{cxx} failed:\n{}", String::from_utf8_lossy(&built.stderr));
    let ran = Command::new(&exe).output().expect("run the emulated kernels");
    let _ = std::fs::remove_file(&exe);
    let report = String::from_utf8_lossy(&ran.stdout);
    println!("{report}");
    assert!(ran.status.success(), "a case exceeded its bound:\n{report}{}", String::from_utf8_lossy(&ran.stderr));
    // Five cases, each with all five errors: a run that checked nothing does not pass.
    let full = |l: &&str| [" o ", " lse ", " dq ", " dk ", " dv "].iter().all(|k| l.contains(k));
    assert_eq!(report.lines().filter(full).count(), 5, "{report}");
}
