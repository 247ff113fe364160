"""torch's scaled_dot_product_attention (flash backend) at the bench shape: b 8, 16 heads over
8 KV heads (GQA as torch does it: k and v repeated), seq 2048, head dim 64, causal, bf16. Prints
one JSON line: forward and forward+backward ms and TFLOP/s (the causal half of the products, as
`hyworld bench kernels` counts them). Run on the GPU machine by ops/gpu/*-round.sh."""
import json, torch, torch.nn.functional as F
from torch.nn.attention import sdpa_kernel, SDPBackend
b, h, kv, s, d = 8, 16, 8, 2048, 64
q = torch.randn(b, h, s, d, device="cuda", dtype=torch.bfloat16, requires_grad=True)
k = torch.randn(b, kv, s, d, device="cuda", dtype=torch.bfloat16, requires_grad=True)
v = torch.randn(b, kv, s, d, device="cuda", dtype=torch.bfloat16, requires_grad=True)
g = torch.randn(b, h, s, d, device="cuda", dtype=torch.bfloat16)
def fwd():
    return F.scaled_dot_product_attention(q, k.repeat_interleave(h // kv, 1), v.repeat_interleave(h // kv, 1), is_causal=True)
def step():
    fwd().backward(g)
def ms(f, n=20):
    for _ in range(3): f()
    torch.cuda.synchronize(); t = [torch.cuda.Event(enable_timing=True) for _ in range(2)]
    t[0].record()
    for _ in range(n): f()
    t[1].record(); torch.cuda.synchronize(); return t[0].elapsed_time(t[1]) / n
with sdpa_kernel(SDPBackend.FLASH_ATTENTION):
    with torch.no_grad():
        f = ms(fwd)
    fb = ms(step)
flops = 2.0 * b * h * s * s * d
print(json.dumps({"torch": torch.__version__, "sdpa_flash_fwd_ms": round(f, 3), "sdpa_flash_fwd_bwd_ms": round(fb, 3),
                  "fwd_tflops": round(flops / f / 1e9, 1), "fwd_bwd_tflops": round(3.5 * flops / fb / 1e9, 1)}))
