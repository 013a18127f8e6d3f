# The CPU default: a 2-layer Qwen3 (width 64) and a 2-layer SigLIP vision tower (width 64) at 64x128,
# randomly initialised, so both towers train fully (LoRA on a random base would learn little).
model:
  vla:
    llm:
      model_type: qwen3
      train_mode: full
      config:
        hidden_size: 64
        intermediate_size: 128
        num_hidden_layers: 2
        num_attention_heads: 4
        num_key_value_heads: 2
        head_dim: 16
        vocab_size: 16
        max_position_embeddings: 512
    vision:
      enabled: true
      pool_grid: [2, 4]
      tower:
        model_type: siglip_vision_model
        train_mode: full
        config:
          hidden_size: 64
          intermediate_size: 128
          num_hidden_layers: 2
          num_attention_heads: 4
          image_size: 64
          patch_size: 16
    decoder:
      d_model: 64
      layers: 2
      heads: 4
