//! Hierarchical K-Means scene partition tree (filled in by the kmeans_tree issue).
