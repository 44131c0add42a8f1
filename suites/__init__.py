"""Benchmark suites: one package per benchmark, each keeping its simulator quirks to itself."""
