"""The Rerun views the application logs: one run's analysis, a comparison, the study, a sweep."""
