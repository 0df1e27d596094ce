"""The Markdown reports the application writes: one run's analysis, a comparison, the study, a sweep."""
