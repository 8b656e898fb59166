"""Per-scan quality control (DESIGN.md §2.6): ``quality`` computes each registered
scan's signals (coverage, landmark and registration residuals, double surfaces,
scale) and the flags they raise. Stands on the floors below it.
"""
