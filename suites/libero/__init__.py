"""LIBERO (robosuite/MuJoCo) under the standard OpenVLA/openpi evaluation protocol."""
from vla_bench.suites.libero.suite import LiberoSuite

__all__ = ["LiberoSuite"]
