"""MLflow and provenance: the store, the runs' records, serving, the data manifest."""
