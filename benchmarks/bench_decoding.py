"""Decoding speed of AR, Jacobi, ID and JD3P on one small Emu3 model and one UD-VLA layout (CPU).

Speed = generated gen-window positions per second of decoding-loop wall time (no VQ, prompt building
or FAST decode), the same numerator (the full window L) for every decoder: AR and Jacobi fill the
whole window (EOA stopping off), so every decoder does the same job. Mean of per-call speeds.
Peak memory = rise of the process's peak RSS during the call (VmHWM reset through clear_refs).
Prints a markdown table. Weights are random: Jacobi's convergence on a trained model is not shown.

    python benchmarks/bench_decoding.py [--layout calvin-small|tiny] [--calls 2] [--threads 1]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, tiny_config
from vla_bench.adapters.udvla.context import PrefixContext
from vla_bench.adapters.udvla.decoders import ar_decode, id_decode, jacobi_decode
from vla_bench.adapters.udvla.jd3p import jd3p_decode
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, TokenLayout, tiny_layout


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layout", default="calvin-small", choices=["calvin-small", "tiny"])
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=72, help="JD3P steps (released: 72)")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--layers", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if args.layout == "calvin-small":  # CALVIN grids and window (L = 817), scaled-down vocabulary
        lay = TokenLayout(base=2304, codebook=4096, fast_vocab=2048)
    else:
        lay = tiny_layout()
    cfg = tiny_config(lay, hidden_size=args.hidden, layers=args.layers, heads=4, kv_heads=2,
                      intermediate_size=2 * args.hidden, max_position_embeddings=4096)
    bb = Backbone(build_lm(cfg, seed=0), lay)
    text = ByteTextTokenizer().encode("open the drawer and push the blue block", max_len=lay.text_len)
    cur = [[(7 * i + v) % lay.codebook for i in range(h * w)] for v, (_, h, w) in enumerate(lay.views)]
    prefix = torch.tensor(lay.prefix(text, cur))
    window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
    L = len(window)
    id_img, id_act = max(1, round(args.steps * 64 / 72)), max(1, round(args.steps * 28 / 72))

    runs = {
        "AR (KV cache, greedy)": ("causal", True, lambda c: ar_decode(c, window, stop_at_eoa=False)),
        "Jacobi (block 64, max 8 iters)": ("causal", True,
                                           lambda c: jacobi_decode(c, window, block=64, max_iter=8, stop_at_eoa=False)),
        f"ID ({id_img}+{id_act} steps)": ("token_level", True,
                                          lambda c: id_decode(c, window, image_steps=id_img, action_steps=id_act)),
        f"JD3P ({args.steps} steps, prefix KV cache)": ("token_level", True,
                                                      lambda c: jd3p_decode(c, window, steps=args.steps)),
        f"JD3P ({args.steps} steps, no cache)": ("token_level", False,
                                               lambda c: jd3p_decode(c, window, steps=args.steps)),
        f"JD3P released loop ({args.steps} steps, released mask, no cache)": (
            "released", False, lambda c: jd3p_decode(c, window, steps=args.steps, variant="released")),
    }
    rows = []
    with torch.no_grad():
        for name, (rule, cache, fn) in runs.items():
            speeds, secs, fws, peaks = [], [], [], []
            for i in range(args.calls + 1):  # the first call is a warm-up, not counted
                base = _rss_kb("VmRSS")
                _reset_peak()
                t0 = time.perf_counter()
                ctx = PrefixContext(bb, prefix, rule, use_cache=cache)
                res = fn(ctx)
                dt = time.perf_counter() - t0  # includes the prefix prefill
                if i == 0:
                    continue
                peaks.append(max(0, _rss_kb("VmHWM") - base) / 1024)
                speeds.append(L / dt)
                secs.append(dt)
                fws.append(ctx.forwards + (1 if cache else 0))
            rows.append((name, statistics.mean(fws), statistics.mean(secs), statistics.mean(speeds), max(peaks)))

    ar_speed = rows[0][3]
    n_params = sum(p.numel() for p in bb.lm.parameters())
    print(f"UD-VLA decoding on CPU ({args.threads} thread(s)): layout {args.layout} "
          f"(prefix {len(prefix)}, gen window L={L}, vocab {lay.vocab_size}), Emu3 text model "
          f"{args.layers} layers x {args.hidden} hidden ({n_params / 1e6:.1f} M params, random weights), "
          f"{args.calls} timed call(s) each after a warm-up\n")
    print("| decoder | forwards / call | s / call | tokens/s | vs AR | peak RSS rise (MB) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, fw, s, v, peak in rows:
        print(f"| {name} | {fw:.0f} | {s:.2f} | {v:.1f} | {v / ar_speed:.1f}x | {peak:.0f} |")
    print("\nPaper (8B, H100): AR 50.2, Jacobi 101.6, ID 144.4, JD3P 219.3 tokens/s (1.0x / 2.0x / 2.9x / 4.3x).")


if __name__ == "__main__":
    main()
