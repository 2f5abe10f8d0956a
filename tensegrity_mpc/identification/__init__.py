# SPDX-License-Identifier: Apache-2.0
"""Grey-box identification of the mechanism from recorded runs (`tensegrity-identify`)."""
