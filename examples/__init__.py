"""Examples of safe_shield (``custom_env.py``, ``sb3_under_shield.py``); the shipped setups of
gymnasium's toy-text envs are :mod:`safe_shield.experiments.toy_text`."""
