"""Decoding speed of AR, Jacobi, ID and JD3P on one small Emu3 model and one UD-VLA layout (CPU).

Generated block (the same for every decoder): the future-image window (both views, BOI/EOI pre-filled)
plus the action window (BOA pre-filled, then slots up to EOA), L positions; the prefix (BOS, text, current
image) is prefilled once into the KV cache by every cached decoder and is not counted. Speed = L / wall
time of one call (prefix prefill included; no VQ, prompt building or FAST decode), mean over calls. AR and
Jacobi fill the whole block (EOA stopping off), so every decoder produces the same L positions.
Peak memory = rise of the process's peak RSS during the call (VmHWM reset through clear_refs).
Prints a markdown table. Weights are random: Jacobi's convergence on a trained model is not shown.

    python benchmarks/bench_decoding.py [--layout calvin-small|tiny] [--calls 2] [--threads 1] [--extra-steps 8]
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


def _block_layout(lay: TokenLayout, window: torch.Tensor) -> str:
    views = " + ".join(f"{name} {lay.view_len(h, w)}" for name, h, w in lay.views)
    n_img = sum(lay.view_len(h, w) for _, h, w in lay.views)
    n_gen = int((window == lay.MASK).sum())
    return (f"future image {views} = {n_img} + action window {lay.action_len} = {len(window)} positions "
            f"({n_gen} generated, {len(window) - n_gen} pre-filled BOI/EOI/BOA)")


def _measure(bb, prefix, rule, cache, fn, calls):
    speeds, secs, fws, peaks, prefills = [], [], [], [], []
    for i in range(calls + 1):  # the first call is a warm-up, not counted
        base = _rss_kb("VmRSS")
        _reset_peak()
        t0 = time.perf_counter()
        ctx = PrefixContext(bb, prefix, rule, use_cache=cache)
        t1 = time.perf_counter()
        res = fn(ctx)
        dt = time.perf_counter() - t0  # includes the prefix prefill
        if i == 0:
            continue
        peaks.append(max(0, _rss_kb("VmHWM") - base) / 1024)
        speeds.append(len(res.window) / dt)
        secs.append(dt)
        prefills.append(t1 - t0)
        fws.append(ctx.forwards + (1 if cache else 0))
    return statistics.mean(fws), statistics.mean(secs), statistics.mean(speeds), max(peaks), statistics.mean(prefills)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layout", default="calvin-small", choices=["calvin-small", "tiny"])
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=72, help="JD3P steps (released CALVIN: 72)")
    ap.add_argument("--extra-steps", default="", help="comma list of further JD3P step counts (cached rows)")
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

    def jd3p(steps, variant="paper"):
        return lambda c: jd3p_decode(c, window, steps=steps, variant=variant)

    runs = {
        "AR (KV cache, greedy)": ("causal", True, lambda c: ar_decode(c, window, stop_at_eoa=False)),
        "Jacobi (block 64, max 8 iters)": ("causal", True,
                                           lambda c: jacobi_decode(c, window, block=64, max_iter=8, stop_at_eoa=False)),
        f"ID ({id_img}+{id_act} steps, prefix KV cache)": (
            "token_level", True, lambda c: id_decode(c, window, image_steps=id_img, action_steps=id_act)),
        f"JD3P ({args.steps} steps, prefix KV cache)": ("token_level", True, jd3p(args.steps)),
        f"JD3P ({args.steps} steps, no cache)": ("token_level", False, jd3p(args.steps)),
        f"JD3P released loop ({args.steps} steps, no cache)": ("released", False, jd3p(args.steps, "released")),
    }
    for t in (int(x) for x in args.extra_steps.split(",") if x.strip()):
        runs[f"JD3P ({t} steps, prefix KV cache)"] = ("token_level", True, jd3p(t))
    rows, prefill = [], []
    with torch.no_grad():
        for name, (rule, cache, fn) in runs.items():
            fw, s, v, peak, pf = _measure(bb, prefix, rule, cache, fn, args.calls)
            rows.append((name, rule, fw, s, v, peak, pf))
            if cache:
                prefill.append(pf)

    ar_speed, ar_fw, ar_s = rows[0][4], rows[0][2], rows[0][3]
    n_params = sum(p.numel() for p in bb.lm.parameters())
    print(f"UD-VLA decoding on CPU ({args.threads} thread(s)), layout {args.layout}: Emu3 text model "
          f"{args.layers} layers x {args.hidden} hidden ({n_params / 1e6:.1f} M params, random weights, float32), "
          f"vocab {lay.vocab_size}, {args.calls} timed call(s) each after a warm-up.")
    print(f"Generated block, every decoder: {_block_layout(lay, window)}. Prefix (BOS + text + current image) "
          f"{len(prefix)} tokens, prefilled once per call in {1e3 * statistics.mean(prefill):.0f} ms by the cached "
          f"decoders (included in s/call, not counted as generated).\n")
    print("| decoder | mask | sequential forwards / call | ms / forward | s / call | generated tokens/s | vs AR "
          "| peak RSS rise (MB) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, rule, fw, s, v, peak, _ in rows:
        print(f"| {name} | {rule} | {fw:.0f} | {1e3 * s / fw:.1f} | {s:.2f} | {v:.1f} | {v / ar_speed:.1f}x | {peak:.0f} |")
    jd, pf = rows[3], rows[3][6]
    n_steps = jd[2] - 1  # the paper schedule reveals a share of the remaining masks: it may end before T
    ar_step = (ar_s - rows[0][6]) / (ar_fw - 1)
    jd_step = (jd[3] - pf) / n_steps
    budget = (ar_s / 4.3 - pf) / n_steps
    print(f"\nAR: {1e3 * ar_step:.2f} ms per 1-token step. JD3P (T={args.steps}, {n_steps:.0f} steps run): "
          f"{1e3 * jd_step:.1f} ms per step ({L}-token block over {len(prefix) + L} keys, logits on the masked "
          f"positions) = {jd_step / ar_step:.1f}x an AR step. 4.3x with {n_steps:.0f} steps needs <= "
          f"{1e3 * budget:.1f} ms per step ({budget / ar_step:.1f}x an AR step); at the measured step cost it "
          f"needs <= {max(0.0, (ar_s / 4.3 - pf) / jd_step):.1f} steps.")
    print("Paper (8B, H100): AR 50.2, Jacobi 101.6, ID 144.4, JD3P 219.3 tokens/s (1.0x / 2.0x / 2.9x / 4.3x).")


if __name__ == "__main__":
    main()
