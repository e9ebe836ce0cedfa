"""longdpm core: stage contract, params, fingerprints, artifact store, planning, CLI. Never imports torch."""
