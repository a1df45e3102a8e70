"""Force Dimension's Omega.7 (the paper's master device) through forcedimension-core: an adapter, untested."""
