"""Flax networks of Appendix B: the per-agent Q network shared by every algorithm, Dec-ADQN's
centralized critic U, and the QMIX / QPLEX mixers."""
