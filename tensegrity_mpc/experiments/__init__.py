# SPDX-License-Identifier: Apache-2.0
"""Experiments: their definitions, the lockstep loop, and the tools that run them (CLIs)."""
