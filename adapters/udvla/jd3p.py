"""JD3P: joint discrete denoising of the future-image and action window (spec section 4).

``variant="paper"``: all unknown positions start as MASK (BOI/EOI/BOA pre-filled); at step k of T the
mask ratio is rho_k = cos(pi/2 * k/(T+1)) (the paper's rho_t, t = T+1-k); confidence = max probability
at each masked position; the top (1-rho_k)|M_k| are revealed by tempered Gumbel-max sampling (the last
step reveals the rest); once an EOA is committed, later action positions are fixed to MASK.
``variant="released"``: the released loop (sample every masked position, confidence = log p(sampled) +
annealed Gumbel noise, keep floor(L cos(pi/2 k/T)) masked, output = last samples, 72 steps).

The variant picks the loop (paper: commit only the chosen positions, output = the committed window; released:
sample every masked position each step, output = the last samples). Each decoding knob is its own option, with
the variant's value as the default (``DEFAULTS``): ``temperature`` (of the committed token; 0 = argmax),
``confidence`` (``max``: the max probability; ``committed``: the probability of the token that would be
committed; both untempered), ``schedule`` (``literal``: ``paper_reveal_count``; ``release``: keep
``floor(L cos(pi/2 k/T))`` masked, L counting pre-filled slots, so every one of the T forwards runs),
``after_eoa`` (``freeze``: slots after a committed EOA are set to MASK and leave the masked set, so they are
never committed and the schedule stops counting them; ``compete``: the release's, the model sees them masked
but they stay in the masked set and take commitments, masked in the output) and ``noise`` (released loop only:
the starting scale of the annealed Gumbel noise added to the confidence; the release's 1.0).
"""
from __future__ import annotations

import math
import time

import torch

from vla_bench.adapters.udvla.context import ACTION, FIXED, IMAGE, DecodeResult, PrefixContext, first_eoa, window_kinds

FMAX = torch.finfo(torch.float32).max
SCHEDULES = ("literal", "release")
CONFIDENCES = ("max", "committed")
AFTER_EOA = ("freeze", "compete")
# variant -> its default (schedule, confidence, after_eoa); temperature 1.0 and noise 1.0 for both
DEFAULTS = {"paper": ("literal", "max", "freeze"), "released": ("release", "committed", "compete")}


def paper_reveal_count(k: int, T: int, n_masked: int) -> int:
    """Tokens revealed at step k (1-based) of T with n_masked masked positions (paper schedule)."""
    if n_masked <= 0:
        return 0
    if k >= T:
        return n_masked
    rho = math.cos(math.pi / 2 * k / (T + 1))
    return int(min(n_masked, max(1, round((1 - rho) * n_masked))))


def released_keep_masked(k: int, T: int, L: int, n_masked: int) -> int:
    """Positions left masked after step k in the released code: floor(L cos(pi/2 k/T)) clamped to [1, |M|-1]
    (the release's ``max(1, min(|M|-1, mask_len))``: one slot stays masked to the end, its value comes from the
    last step's sample, so every one of the T forwards runs)."""
    if n_masked <= 0:
        return 0
    m = math.floor(L * math.cos(math.pi / 2 * k / T))
    return max(1, min(m, n_masked - 1))


def released_taus(T: int) -> list[float]:
    """tau_k = tau_{k-1} (1 - k/T), tau_0 = 1 (the confidence-noise scale at each step)."""
    taus, tau = [], 1.0
    for k in range(1, T + 1):
        tau *= 1 - k / T
        taus.append(tau)
    return taus


def gumbel(shape, generator: torch.Generator, device) -> torch.Tensor:
    u = torch.rand(shape, generator=generator, device=device).clamp_(1e-20, 1 - 1e-7)
    return -torch.log(-torch.log(u))


def _fix_after_eoa(gen: torch.Tensor, kinds: torch.Tensor, frozen: torch.Tensor, mask_id: int, eoa_id: int) -> None:
    hit = ((gen == eoa_id) & (kinds == ACTION)).nonzero()
    if len(hit):
        after = torch.zeros_like(frozen)
        after[int(hit[0]) + 1:] = True
        after &= kinds != FIXED
        gen[after] = mask_id
        frozen |= after


def resolve_knobs(variant: str, schedule: str | None = None, confidence: str | None = None,
                  after_eoa: str | None = None, eoa_freeze: bool | None = None) -> tuple[str, str, str]:
    """(schedule, confidence, after_eoa): each given value, else the variant's default. ``eoa_freeze`` (the
    older flag) maps to ``after_eoa`` (True = freeze, False = compete)."""
    if variant not in DEFAULTS:
        raise ValueError(f"JD3P variant must be 'paper' or 'released', got {variant!r}")
    d_sched, d_conf, d_after = DEFAULTS[variant]
    if after_eoa is None and eoa_freeze is not None:
        after_eoa = "freeze" if eoa_freeze else "compete"
    schedule, confidence, after_eoa = schedule or d_sched, confidence or d_conf, after_eoa or d_after
    for name, val, allowed in (("schedule", schedule, SCHEDULES), ("confidence", confidence, CONFIDENCES),
                               ("after_eoa", after_eoa, AFTER_EOA)):
        if val not in allowed:
            raise ValueError(f"JD3P {name} must be one of {', '.join(allowed)}, got {val!r}")
    return schedule, confidence, after_eoa


def _sample(logits: torch.Tensor, temperature: float, g: torch.Generator, multinomial: bool) -> torch.Tensor:
    """Row indices of the committed token: argmax at temperature 0; else tempered sampling (``multinomial``:
    torch.multinomial on softmax(logits / t), the released loop's draw; otherwise Gumbel-max)."""
    if temperature <= 0:
        return logits.argmax(-1)
    lg = logits / temperature if temperature != 1 else logits
    if multinomial:
        return torch.multinomial(torch.softmax(lg, -1), 1, generator=g)[:, 0]
    return (lg + gumbel(lg.shape, g, logits.device)).argmax(-1)


class JD3PState:
    """One sample's denoising state, advanced one step at a time by a caller that runs the forwards.

    ``input_window()`` is what the model sees this step (None when the sample is finished), ``update(hidden,
    project)`` takes the hidden states [L, H] that predict each window position and ``project(rows, kind)``
    -> (logits over the allowed ids of ``kind``, those ids). ``jd3p_decode`` (one sample) and
    ``jd3p_decode_batch`` (B samples, one batched forward per step) drive the same states, so a batch gives
    exactly what B separate calls give. ``generator``: share one across phases (the released two-stage
    decoder does); ``tau0``: the released loop's starting confidence-noise scale (carried across phases;
    default ``noise``). ``schedule`` / ``confidence`` / ``after_eoa``: see the module docstring.

    Per-call stats (``result().info``): ``committed_per_step`` (slots committed to the window at each step),
    ``eoa_step`` (the step that committed the output's EOA; None without one), ``after_eoa_commits``
    (commitments made at slots after the output's EOA, discarded), ``from_last_sample`` (released loop:
    output slots never committed, taken from the last step's sample).
    """

    def __init__(self, layout, window: torch.Tensor, steps: int, seed: int = 42, temperature: float = 1.0,
                 variant: str = "paper", eoa_freeze: bool | None = None, device=None,
                 generator: torch.Generator | None = None, tau0: float | None = None, schedule: str | None = None,
                 confidence: str | None = None, after_eoa: str | None = None, noise: float | None = None) -> None:
        self.schedule, self.confidence, self.after_eoa = resolve_knobs(variant, schedule, confidence, after_eoa,
                                                                      eoa_freeze)
        self.lay, self.steps, self.variant, self.temperature = layout, int(steps), variant, float(temperature)
        device = device if device is not None else window.device
        self.gen = window.to(device).long().clone()
        self.kinds = window_kinds(self.gen, layout)
        self.frozen = torch.zeros_like(self.gen, dtype=torch.bool)
        self.g = generator if generator is not None else torch.Generator(device=self.gen.device).manual_seed(int(seed))
        self.eoa_freeze = self.after_eoa == "freeze"
        self.noise = 1.0 if noise is None else float(noise)
        self.tau = float(self.noise if tau0 is None else tau0)
        self.k, self.forwards, self.done = 0, 0, False
        self.out = self.gen.clone()
        self._masked = None
        self.committed_per_step: list[int] = []
        self._commits = torch.zeros(len(self.gen), dtype=torch.long)      # commitments per slot
        self._commit_step = torch.zeros(len(self.gen), dtype=torch.long)  # the step of each slot's last commitment

    def _masked_positions(self) -> torch.Tensor:
        return ((self.gen == self.lay.MASK) & (self.kinds != FIXED) & ~self.frozen).nonzero()[:, 0]

    def input_window(self) -> torch.Tensor | None:
        """The ids the model sees at the next step, or None when the sample is finished."""
        if self.done or self.k >= self.steps:
            self.done = True
            return None
        lay = self.lay
        if self.variant == "paper":
            inp = self.gen
        else:
            inp = self.gen.clone()
            e = first_eoa(self.gen, lay)
            if e is not None and e < len(self.gen) - 1:  # the released slice masks everything when e = L-1
                inp[e + 1:] = lay.MASK
            if self.eoa_freeze:
                _fix_after_eoa(self.gen, self.kinds, self.frozen, lay.MASK, lay.EOA)
        masked = self._masked_positions()
        if not len(masked):
            self.done = True
            return None
        self._masked = masked
        return inp

    def _rows(self, hidden, project, positions):
        for kind in (IMAGE, ACTION):
            pos = positions[self.kinds[positions] == kind]
            if len(pos):
                logits, ids = project(hidden[pos], kind)
                yield pos, logits, ids

    def _record(self, masked: torch.Tensor) -> None:
        """Count this step's commitments: masked slots that now hold a token."""
        new = masked[self.gen[masked] != self.lay.MASK].cpu()
        self.committed_per_step.append(len(new))
        self._commits[new] += 1
        self._commit_step[new] = self.k

    def _n_reveal(self, k: int, T: int, n_masked: int) -> int:
        if self.schedule == "literal":
            return paper_reveal_count(k, T, n_masked)
        if k >= T:
            return n_masked
        return n_masked - released_keep_masked(k, T, len(self.gen), n_masked)

    def update(self, hidden: torch.Tensor, project) -> None:
        self.k += 1
        self.forwards += 1
        k, T, lay, masked, g = self.k, self.steps, self.lay, self._masked, self.g
        dev = self.gen.device
        if self.variant == "paper":
            conf, rows = [], []
            for pos, logits, ids in self._rows(hidden, project, masked):
                probs = torch.softmax(logits, -1)
                if self.confidence == "max":
                    conf.append(probs.max(-1).values)
                    rows.append((pos, logits, ids, None))
                else:  # the committed token's probability: draw first, then rank the draws
                    pick = _sample(logits, self.temperature, g, multinomial=False)
                    conf.append(probs.gather(1, pick[:, None])[:, 0])
                    rows.append((pos, logits, ids, pick))
            conf = torch.cat(conf)
            order = torch.cat([r[0] for r in rows])
            n = self._n_reveal(k, T, len(order))
            chosen = torch.zeros_like(self.frozen)
            chosen[order[torch.topk(conf, n).indices]] = True
            for pos, logits, ids, pick in rows:
                sel = chosen[pos].nonzero()[:, 0]
                if not len(sel):
                    continue
                if pick is None:
                    self.gen[pos[sel]] = ids[_sample(logits[sel], self.temperature, g, multinomial=False)]
                else:
                    self.gen[pos[sel]] = ids[pick[sel]]
            self._record(masked)
            if self.eoa_freeze:
                _fix_after_eoa(self.gen, self.kinds, self.frozen, lay.MASK, lay.EOA)
            self.out = self.gen
            return
        L = len(self.gen)
        sampled = self.gen.clone()
        p_sel = torch.full((L,), FMAX, device=dev)
        for pos, logits, ids in self._rows(hidden, project, masked):
            probs = torch.softmax(logits, -1)
            if self.temperature == 1:  # the release's draw, unchanged
                pick = torch.multinomial(probs, 1, generator=g)[:, 0]
            else:
                pick = _sample(logits, self.temperature, g, multinomial=True)
            sampled[pos] = ids[pick]
            p_sel[pos] = (probs.gather(1, pick[:, None])[:, 0] if self.confidence == "committed"
                          else probs.max(-1).values)
        self.tau *= 1 - k / T
        conf = torch.log(p_sel.clamp(min=1e-20)) + self.tau * gumbel((L,), g, dev)
        m = len(masked) - self._n_reveal(k, T, len(masked)) if self.schedule == "literal" else \
            released_keep_masked(k, T, L, len(masked))
        if m > 0:
            thr = torch.sort(conf).values[m]
            self.gen = torch.where(conf < thr, torch.full_like(sampled, lay.MASK), sampled)
        else:
            self.gen = sampled
        self._record(masked)
        self.out = sampled

    def result(self, seconds: float = 0.0) -> DecodeResult:
        out = self.out.clone()
        if self.variant == "released":
            e = first_eoa(out, self.lay)
            if e is not None:
                out[e + 1:][self.kinds[e + 1:] != FIXED] = self.lay.MASK
        e = first_eoa(out, self.lay)
        last_sample = ((self.gen == self.lay.MASK) & (out != self.lay.MASK) & (self.kinds != FIXED)).cpu()
        commit_step = self._commit_step.clone()
        commit_step[last_sample] = self.k
        info = {"variant": self.variant, "steps": self.steps, "tau": self.tau, "temperature": self.temperature,
                "schedule": self.schedule, "confidence": self.confidence, "after_eoa": self.after_eoa,
                "committed_per_step": list(self.committed_per_step),
                "eoa_step": None if e is None else int(commit_step[e]) or None,
                "after_eoa_commits": 0 if e is None else int(self._commits[e + 1:].sum()),
                "from_last_sample": int(last_sample.sum())}
        if self.variant == "released":
            info["noise"] = self.noise
        return DecodeResult(window=out.cpu(), positions=len(out) if e is None else e + 1, forwards=self.forwards,
                            seconds=seconds, info=info)


@torch.no_grad()
def jd3p_decode(ctx: PrefixContext, window: torch.Tensor, steps: int = 16, seed: int = 42,
                temperature: float = 1.0, variant: str = "paper", eoa_freeze: bool | None = None,
                generator: torch.Generator | None = None, tau0: float | None = None, **knobs) -> DecodeResult:
    """Denoise ``window`` (init gen window with MASK at unknown positions) after ``ctx``'s prefix.
    ``knobs``: ``schedule``, ``confidence``, ``after_eoa``, ``noise`` (``JD3PState``)."""
    t0 = time.perf_counter()
    st = JD3PState(ctx.layout, window, steps, seed, temperature, variant, eoa_freeze, device=ctx.prefix.device,
                   generator=generator, tau0=tau0, **knobs)
    while (inp := st.input_window()) is not None:
        st.update(ctx.predict(inp), ctx.restricted_logits)
    return st.result(time.perf_counter() - t0)


@torch.no_grad()
def jd3p_decode_batch(bctx, windows, steps: int = 16, seeds=42, temperature: float = 1.0, variant: str = "paper",
                      eoa_freeze: bool | None = None, **knobs) -> list[DecodeResult]:
    """JD3P over B samples at once: one batched forward per step (``bctx``: a ``BatchContext``), per-sample
    masks, schedules, EOA handling and generators. Finished samples are carried along unchanged (their rows
    are computed and ignored) so the batch shape stays fixed."""
    t0 = time.perf_counter()
    windows = [w.long() for w in windows]
    if isinstance(seeds, int):
        seeds = [seeds] * len(windows)
    states = [JD3PState(bctx.layout, w, steps, s, temperature, variant, eoa_freeze, device=bctx.device, **knobs)
              for w, s in zip(windows, seeds)]
    while True:
        inputs = [st.input_window() for st in states]
        live = [i for i, x in enumerate(inputs) if x is not None]
        if not live:
            break
        batch = torch.stack([x if x is not None else st.gen for x, st in zip(inputs, states)])
        hidden = bctx.predict(batch)
        for i in live:
            states[i].update(hidden[i], bctx.restricted_logits)
    dt = time.perf_counter() - t0
    return [st.result(dt) for st in states]
