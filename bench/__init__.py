# SPDX-License-Identifier: Apache-2.0
"""Benchmarks of tensegrity_mpc (``make bench``); see bench/results/README.md."""
