"""The ABot-M0 action expert: a DiT over action chunks trained with action-manifold learning."""
