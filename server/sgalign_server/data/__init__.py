"""Training and benchmark data: synthetic scenes, derived modalities, the sub-scan pair protocol."""
