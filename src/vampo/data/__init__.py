"""Datasets: the CALVIN layout (writer, reader, windows, check), generation, text embeddings, latent cache."""
