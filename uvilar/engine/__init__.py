"""Training, inference, evaluation and pictures over any model plugin (they know only the contract)."""
