"""Networks of srcloc: frozen feature extractors and the hierarchical scene classifier."""
