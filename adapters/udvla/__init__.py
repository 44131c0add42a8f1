"""UD-VLA (Unified Diffusion VLA) policy adapter: JD3P decoding over an Emu3 backbone.

Modules: ``layout`` (token ids and sequences), ``fast`` (FAST action tokenizer), ``normalize``,
``masks`` (hybrid attention), ``backbone`` (Emu3 LM), ``vq`` (image tokenizers), ``jd3p`` and
``decoders`` (JD3P, AR, Jacobi, ID), ``training``, ``checkpoint``, ``policy`` (UDVLAPolicy).
Importing this package imports nothing heavy.
"""
