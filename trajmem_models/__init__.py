"""trajmem_models: learned query producers, scorers and gates (filled by later issues)."""
