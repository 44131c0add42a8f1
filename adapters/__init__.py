"""Policy adapters: UD-VLA, baselines, experts, remote policies."""
