"""Goal-generation quality metrics (GEVRM paper, Table 1): FID, FVD, LPIPS, SSIM, PSNR.

Clean-room torch implementations, batched and streaming; see docs/metrics.md
for the protocols followed. ``run.compute_metrics`` is the stage behind `gevrm metrics`.
"""
