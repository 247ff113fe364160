"""Registers, spills and shared memory of the NVRTC flash kernels (trainer/src/model/kernels/
flash.cu) for sm_90, without a GPU: compiles flash.cu with NVRTC as flash_nvrtc.rs does, then
runs ptxas -v on the PTX. Use it before a GPU round to see whether a kernel change spills.

NVRTC and ptxas come from PyPI's nvidia-cuda-nvrtc-cu12 and nvidia-cuda-nvcc-cu12 wheels,
downloaded and unpacked into $PTXINFO_CACHE (default /var/tmp/nvcc) on the first run.

Usage: python3 ops/gpu/ptxinfo.py [-DFORWARD_ROWS_64=128 ...]
(the -D options after the defaults override them: flash_plan.rs's NvrtcRows::defines)."""
import ctypes, glob, os, re, subprocess, sys, zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CACHE = os.environ.get("PTXINFO_CACHE", "/var/tmp/nvcc")
DEFAULTS = ["-DFORWARD_ROWS_64=64", "-DDQ_ROWS_64=64", "-DFORWARD_ROWS_128=64", "-DDQ_ROWS_128=64"]


def tool(pattern, wheel):
    found = glob.glob(os.path.join(CACHE, "x", pattern))
    if not found:
        os.makedirs(CACHE, exist_ok=True)
        subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-q", "-d", CACHE, wheel], check=True)
        for w in glob.glob(os.path.join(CACHE, wheel.replace("-", "_") + "*.whl")):
            zipfile.ZipFile(w).extractall(os.path.join(CACHE, "x"))
        found = glob.glob(os.path.join(CACHE, "x", pattern))
    return found[0]


nvrtc = ctypes.CDLL(tool("nvidia/cuda_nvrtc/lib/libnvrtc.so.*[0-9]", "nvidia-cuda-nvrtc-cu12"))
ptxas = tool("nvidia/cuda_nvcc/bin/ptxas", "nvidia-cuda-nvcc-cu12")
os.chmod(ptxas, 0o755)
overrides = {a.split("=")[0]: a for a in sys.argv[1:]}
defines = [overrides.pop(d.split("=")[0], d) for d in DEFAULTS] + list(overrides.values())
opts = ["--gpu-architecture=compute_90", "-DTILE_BLOCKED=2u", "-DTILE_MIXED=1u", "--std=c++17"] + defines
src = open(os.path.join(ROOT, "trainer/src/model/kernels/flash.cu"), "rb").read()
prog = ctypes.c_void_p()
assert nvrtc.nvrtcCreateProgram(ctypes.byref(prog), src, b"flash.cu", 0, None, None) == 0
args = (ctypes.c_char_p * len(opts))(*[o.encode() for o in opts])
rc = nvrtc.nvrtcCompileProgram(prog, len(opts), args)
n = ctypes.c_size_t()
nvrtc.nvrtcGetProgramLogSize(prog, ctypes.byref(n))
log = ctypes.create_string_buffer(n.value)
nvrtc.nvrtcGetProgramLog(prog, log)
if log.value.strip():
    print(log.value.decode())
if rc != 0:
    sys.exit("NVRTC failed (%d)" % rc)
nvrtc.nvrtcGetPTXSize(prog, ctypes.byref(n))
ptx = ctypes.create_string_buffer(n.value)
nvrtc.nvrtcGetPTX(prog, ptx)
path = os.path.join(CACHE, "flash.ptx")
open(path, "wb").write(ptx.value)
out = subprocess.run([ptxas, "-v", "-arch=sm_90", path, "-o", os.devnull], capture_output=True, text=True)
if out.returncode:
    sys.exit(out.stderr)
print(" ".join(defines))
kernel = None
for line in out.stderr.splitlines():
    m = re.search(r"Compiling entry function '(\w+)'", line)
    if m:
        kernel = m.group(1)
    elif kernel and ("registers" in line or "spill" in line):
        print("%-20s %s" % (kernel, line.split("info    :")[-1].strip()))
