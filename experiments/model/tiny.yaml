# The CPU default: a 2-layer Qwen3 (width 64) and a 1-layer SigLIP vision tower (width 64, patch 8) at 64x128,
# randomly initialised, so both towers train fully (LoRA on a random base would learn little).
# Patch 8 with max pooling is what lets this tower see a 2x2 px lamp (README, "Seeing the lamp"): at patch 16
# the lamp is 1.6% of a patch and average pooling dilutes it 4x more; the colour then stays too faint for the
# rule token's attention to find, and the AUX head learns the context prior instead. One tower layer instead
# of two pays for the 4x patches within the sweep's 25 minutes and reads the lamp as well (measured, README).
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
      pool: max
      tower:
        model_type: siglip_vision_model
        train_mode: full
        config:
          hidden_size: 64
          intermediate_size: 128
          num_hidden_layers: 1
          num_attention_heads: 4
          image_size: 64
          patch_size: 8
    decoder:
      d_model: 64
      layers: 2
      heads: 4
