"""Everything that builds a bundle and measures it: datasets, the verifier corpus, trainers,
evaluation and their CLIs. Nothing here is loaded to serve a bundle."""
