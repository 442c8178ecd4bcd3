"""torch checkpoint (StreamVGGT `.pth`, STream3R `.safetensors`) → stac-jax orbax checkpoint."""
