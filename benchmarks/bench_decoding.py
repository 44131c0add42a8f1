"""Equal-work decoding benchmark for UD-VLA: AR, Jacobi, ID and JD3P on one model and the CALVIN layout.

Every decoder produces the same output: the future image (both views, 747 positions, BOI/EOI pre-filled) and
the action chunk up to EOA. With random weights nothing emits EOA where a trained model would, so AR and
Jacobi are made to emit it after ``--actions`` action tokens (36: the mean FAST length of a CALVIN chunk),
as the paper counts AR (generated tokens, EOA included); the forward that predicts EOA still runs. Jacobi
iterates every block to its fixed point (so its output is the greedy AR output). JD3P and ID always
process the whole 817-position window; their forwards are counted as they run.

Per decoder: sequential forwards per call (the prefix prefill included for cached decoders), median seconds
per call over up to ``--calls`` calls (none started after ``--row-budget`` seconds; ``--warmup`` untimed
calls first), tokens/s as the paper counts them (JD3P
and ID: 817 positions; AR, Jacobi: tokens up to and including EOA) and at equal work (the common output,
785 positions, for every decoder), the ratio of AR's forwards to the decoder's and of AR's wall time to the
decoder's, and peak memory (CUDA: torch's peak allocation during the call; CPU: rise of the process's peak
RSS during the call, which shows only what exceeds the earlier rows' peak).
Rows: batch 1 for every decoder and a sweep over JD3P's T; batch B (``--batch``) for JD3P, whose batched
decoder runs one forward per step for B observations (tokens/s counts all B; "AR time" for B observations
is B sequential AR calls: AR/Jacobi have no batched form here). The batched released loop (no cache) runs on
CUDA, on CPU only with ``--released-batch``. ``--threads`` repeats the table per CPU thread count (the
later counts run AR, JD3P at ``--steps`` and the batch rows unless ``--all-rows-per-thread``).

    python benchmarks/bench_decoding.py                               # CPU, small model, a few minutes
    python benchmarks/bench_decoding.py --device cuda --size released  # GPU: Emu3 8B shape, random bf16 weights
    # a shorter GPU run (about 4 minutes on an H100): --calls 2 --skip jacobi --sweep 16,72
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from vla_bench.adapters.udvla.backbone import Backbone, build_lm, random_lm, text_config, tiny_config
from vla_bench.adapters.udvla.context import BatchContext, PrefixContext
from vla_bench.adapters.udvla.decoders import ar_decode, id_decode, jacobi_decode
from vla_bench.adapters.udvla.jd3p import jd3p_decode, jd3p_decode_batch
from vla_bench.adapters.udvla.layout import ByteTextTokenizer, TokenLayout, calvin_layout

PAPER = "Paper (8B, H100): AR 50.2, Jacobi 101.6, ID 144.4, JD3P 219.3 tokens/s (1.0x / 2.0x / 2.9x / 4.3x)."


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _reset_peak(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        return
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_mb(device: str, base_kb: int) -> float:
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return max(0, _rss_kb("VmHWM") - base_kb) / 1024


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def build(size: str, device: str, dtype: torch.dtype, hidden: int, layers: int):
    if size == "released":  # the real Emu3 8B shape and UD-VLA vocabulary, random weights
        lay = calvin_layout()
        return Backbone(random_lm(text_config(lay), device=device, dtype=dtype), lay)
    lay = TokenLayout(base=2304, codebook=4096, fast_vocab=2048)  # CALVIN grids (L = 817), small vocabulary
    cfg = tiny_config(lay, hidden_size=hidden, layers=layers, heads=4, kv_heads=2, intermediate_size=2 * hidden,
                      max_position_embeddings=4096)
    return Backbone(build_lm(cfg, seed=0, device=device, dtype=dtype), lay)


def prefixes(lay: TokenLayout, n: int) -> list[torch.Tensor]:
    texts = ["open the drawer and push the blue block", "lift the red block", "turn on the light bulb",
             "push the sliding door to the left", "rotate the pink block right", "close the drawer",
             "stack the blocks", "move the slider to the right"]
    out = []
    for i in range(n):
        text = ByteTextTokenizer().encode(texts[i % len(texts)], max_len=lay.text_len)
        cur = [[(7 * j + 3 * i + v) % lay.codebook for j in range(h * w)] for v, (_, h, w) in enumerate(lay.views)]
        out.append(torch.tensor(lay.prefix(text, cur)))
    return out


def measure(fn, calls: int, device: str, warmup: int = 0, budget_s: float = float("inf")):
    """fn() -> (n_forwards, n_paper_tokens). Up to ``calls`` timed calls, stopping early once ``budget_s``
    seconds are spent (at least one). Returns medians: seconds, forwards, paper tokens; peak MB; calls run."""
    for _ in range(warmup):
        fn()
    secs, fws, toks, peaks = [], [], [], []
    while len(secs) < calls and (not secs or sum(secs) < budget_s):
        base = _rss_kb("VmRSS")
        _reset_peak(device)
        t0 = time.perf_counter()
        fw, tok = fn()
        _sync(device)
        secs.append(time.perf_counter() - t0)
        fws.append(fw)
        toks.append(tok)
        peaks.append(_peak_mb(device, base))
    return statistics.median(secs), statistics.median(fws), statistics.median(toks), max(peaks), len(secs)


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="tiny", choices=["tiny", "released"],
                    help="tiny: 2 layers x 64 hidden on the CALVIN grids; released: Emu3 8B shape")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default=None, help="float32 (CPU default) or bfloat16 (CUDA default)")
    ap.add_argument("--calls", type=int, default=3, help="timed calls per row (median)")
    ap.add_argument("--warmup", type=int, default=0, help="untimed calls per row before the timed ones")
    ap.add_argument("--row-budget", type=float, default=15.0,
                    help="seconds per row after which no further timed call starts (at least one runs)")
    ap.add_argument("--all-rows-per-thread", action="store_true",
                    help="every row at every thread count (default: thread counts after the first run only AR, "
                         "JD3P at T=--steps and the batch rows)")
    ap.add_argument("--threads", default="1,2", help="comma list of CPU thread counts")
    ap.add_argument("--batch", type=int, default=8, help="batch size of the batched JD3P rows (0: none)")
    ap.add_argument("--sweep", default="8,16,32,72", help="JD3P step counts T (prefix-cached rows)")
    ap.add_argument("--steps", type=int, default=72, help="JD3P released-loop steps (CALVIN: 72)")
    ap.add_argument("--id-steps", default="64+28", help="ID image+action steps (CALVIN: 64+28)")
    ap.add_argument("--actions", type=int, default=36, help="action tokens before AR/Jacobi emit EOA")
    ap.add_argument("--released-batch", action="store_true", help="the batched released loop on CPU too")
    ap.add_argument("--jacobi-block", type=int, default=64)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--skip", default="", help="comma list of rows to skip: ar, jacobi, id, sweep, released, batch")
    return ap.parse_args()


def print_tables(rows, threads, args, cuda: bool, equal: int) -> None:
    """One markdown table per thread count: each row's median call, forwards, tokens/s, peak memory."""
    for ti, nt in enumerate(threads):
        if not cuda:
            torch.set_num_threads(nt)
        print(f"### {nt} thread(s)\n" if not cuda else "")
        print("| decoder | mask | batch | forwards / call | s / call | calls | tokens/s (paper count) | "
              "tokens/s (equal work) | AR forwards / forwards | AR time / time | peak MB |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        ar_ref = None
        for name, rule, B, fn, core in rows:
            if ti > 0 and not core and not args.all_rows_per_thread:
                continue
            s, fw, tok, peak, n = measure(fn, args.calls, args.device, args.warmup, args.row_budget)
            if ar_ref is None and name.startswith("AR"):
                ar_ref = (fw, s)
            fr = f"{ar_ref[0] / fw:.1f}x" if ar_ref else "-"
            # batch rows: AR's time for B observations is B sequential calls
            tr = f"{ar_ref[1] * B / s:.2f}x" if ar_ref else "-"
            print(f"| {name} | {rule} | {B} | {fw:.0f} | {s:.3f} | {n} | {tok / s:.1f} | {equal * B / s:.1f} | {fr} "
                  f"| {tr} | {peak:.0f} |", flush=True)
        print()


def main() -> None:
    args = parse_args()
    cuda = args.device.startswith("cuda")
    dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[
        args.dtype or ("bfloat16" if cuda else "float32")]
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    threads = [int(t) for t in args.threads.split(",")] if not cuda else [torch.get_num_threads()]
    sweep = [int(t) for t in args.sweep.split(",") if t.strip()]
    id_img, id_act = (int(x) for x in args.id_steps.split("+"))

    t0 = time.perf_counter()
    bb = build(args.size, args.device, dtype, args.hidden, args.layers)
    build_s = time.perf_counter() - t0
    lay = bb.layout
    pre = prefixes(lay, max(1, args.batch))
    window = torch.tensor(lay.masked_frame() + lay.masked_action_window())
    L = len(window)
    boa = int((window == lay.BOA).nonzero()[0])
    eoa_at = args.actions + 1  # EOA's action slot (slot 1 follows BOA)
    equal = boa + eoa_at + 1  # the common output: image window, BOA, actions, EOA
    n_params = sum(p.numel() for p in bb.lm.parameters())
    weights_mb = sum(p.numel() * p.element_size() for p in bb.lm.parameters()) / 2**20

    def ar():
        r = ar_decode(PrefixContext(bb, pre[0], "causal", use_cache=True), window, eoa_at=eoa_at)
        return r.forwards + 1, r.positions

    def jacobi():
        r = jacobi_decode(PrefixContext(bb, pre[0], "causal", use_cache=True), window, block=args.jacobi_block,
                          max_iter=None, eoa_at=eoa_at)
        return r.forwards + 1, r.positions

    def idd():
        r = id_decode(PrefixContext(bb, pre[0], "token_level", use_cache=True), window, image_steps=id_img,
                      action_steps=id_act)
        return r.forwards + 1, L

    def jd3p(T, rule="token_level", cache=True, variant="paper"):
        def run():
            r = jd3p_decode(PrefixContext(bb, pre[0], rule, use_cache=cache), window, steps=T, variant=variant)
            return r.forwards + (1 if cache else 0), L
        return run

    def jd3p_batch(T, B, rule="token_level", cache=True, variant="paper"):
        def run():
            ctx = BatchContext(bb, pre[:B], rule, use_cache=cache)
            jd3p_decode_batch(ctx, [window] * B, steps=T, variant=variant)
            return ctx.forwards + (1 if cache else 0), L * B
        return run

    rows = []  # (name, mask rule, batch, fn, core: also run at the later thread counts)
    if "ar" not in skip:
        rows.append((f"AR (KV cache, greedy, EOA after {args.actions} actions)", "causal", 1, ar, True))
    if "jacobi" not in skip:
        rows.append((f"Jacobi (block {args.jacobi_block}, to fixed point, EOA after {args.actions} actions)",
                     "causal", 1, jacobi, False))
    if "id" not in skip:
        rows.append((f"ID ({id_img}+{id_act} steps, prefix KV cache)", "token_level", 1, idd, False))
    if "sweep" not in skip:
        for T in sweep:
            rows.append((f"JD3P (T={T}, prefix KV cache)", "token_level", 1, jd3p(T), T == args.steps))
    if "released" not in skip:
        rows.append((f"JD3P released loop (T={args.steps}, no cache)", "released", 1,
                     jd3p(args.steps, "released", False, "released"), True))
    if args.batch > 1 and "batch" not in skip:
        rows.append((f"JD3P (T={args.steps}, prefix KV cache), batch {args.batch}", "token_level", args.batch,
                     jd3p_batch(args.steps, args.batch), True))
        if (cuda or args.released_batch) and "released" not in skip:
            rows.append((f"JD3P released loop (T={args.steps}, no cache), batch {args.batch}", "released",
                         args.batch, jd3p_batch(args.steps, args.batch, "released", False, "released"), True))

    where = torch.cuda.get_device_name() if cuda else "CPU"
    print(f"UD-VLA decoding on {where}, size {args.size}: Emu3 text model {bb.lm.config.num_hidden_layers} layers x "
          f"{bb.lm.config.hidden_size} hidden ({n_params / 1e6:.1f} M params, {weights_mb:.0f} MB, random weights, "
          f"{str(dtype).replace('torch.', '')}, built in {build_s:.1f} s), vocab {lay.vocab_size}; median of "
          f"{args.calls} call(s), {args.warmup} warm-up call(s) per row.")
    print(f"Window {L} positions (image {boa}, action {L - boa}); prefix {len(pre[0])} tokens; equal-work output "
          f"{equal} positions (image + BOA + {args.actions} actions + EOA).\n")
    with torch.no_grad():
        print_tables(rows, threads, args, cuda, equal)
    print(PAPER)
    print("The paper's 4.3x is a GPU (H100) wall-time figure. On a CPU a forward costs roughly in proportion to "
          "its tokens, so the ratio of forward passes and the ratio of wall time are reported separately.")


if __name__ == "__main__":
    main()
