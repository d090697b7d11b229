"""Torch modules of crowdlens: state encoders, the Q-network, the flow density and the LDM.

Modules only: no I/O, no device choice, no simulator imports. Dimensions arrive as plain ints;
their defaults live in ``crowdlens.train.config``.
"""
