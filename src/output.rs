//! Streaming sample output (SPEC §5): safetensors or npy, written to a temporary name and renamed.
