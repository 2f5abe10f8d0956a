# SPDX-License-Identifier: Apache-2.0
"""Model predictive position and stiffness control of a planar tensegrity mechanism.

Layers and what each may import: doc/ARCHITECTURE.md. The module paths of the flat layout
before it still import, with a DeprecationWarning, until 0.2.0 (:mod:`tensegrity_mpc._moved`).
"""

from tensegrity_mpc import _moved

_moved.install()
