"""The labeling service: runs, feedback batches, queries, labels and annotators over REST."""
