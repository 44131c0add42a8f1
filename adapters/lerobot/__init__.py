"""LeRobot policies (ACT, Diffusion, SmolVLA, pi0, ...) as vla-bench policies: ``--policy lerobot`` loads a
LeRobot ``pretrained_model`` folder with LeRobot's own factory (docs/lerobot.md).

LeRobot is imported only when a policy is built (``policy.LeRobotPolicy``), so this package imports without it;
LeRobot 0.4.x pins torch<2.11, so it runs in its own venv through ``--policy-python .venv-lerobot/bin/python``.
"""
