"""The integer controller: ``scheme`` (the arithmetic, the numpy reference of the fixed-point C)
and ``calibrate`` (the scales, the quantisation bound, the agreement report)."""
