"""Task-relevant masks: segmentation backends (click, match, SAM) and tracking (reprojection, Cutie)."""
