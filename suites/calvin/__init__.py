"""CALVIN suite: our own calvin_env-compatible PyBullet env, task oracle and official sequences.

Modules: ``assets`` (the asset pack), ``sequences`` (1000 official chains), ``oracle`` (34 task predicates),
``sim`` (the PyBullet world), ``env`` (the chain episode env), ``suite`` (``CalvinSuite``). Importing this
package does not import PyBullet.
"""
from vla_bench.suites.calvin.suite import CalvinSuite

__all__ = ["CalvinSuite"]
