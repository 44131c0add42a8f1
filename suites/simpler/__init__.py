"""SimplerEnv-WidowX (Bridge) on ManiSkill3: the four visual-matching tasks with their official protocol.

Modules: ``tasks`` (the four Bridge tasks and their layouts), ``protocol`` (the protocol as data),
``assets`` (the ManiSkill asset pack, stand-in detection), ``env`` (the ManiSkill3 episode env),
``expert`` (the scripted expert), ``suite`` (``SimplerSuite``). Importing this package imports no simulator.
"""
from vla_bench.suites.simpler.suite import SimplerSuite

__all__ = ["SimplerSuite"]
