"""The statistical model (DESIGN.md §2.5, paper §3): ``pca`` (incremental regional
PCA, projection, reconstruction) and ``model_quality`` (compactness, generalisation,
specificity, outlierness). Stands on ``stages.geometry`` and ``stages.template``
(the regions are the template's).
"""
