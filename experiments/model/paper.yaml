# Paper scale, for GPUs: a Qwen3-0.6B-sized LLM and a SigLIP-base-sized vision tower at 480x960, bf16,
# LoRA on both towers. Set pretrained_path to local directories (save_pretrained output) to load weights;
# without them the towers are randomly initialised from these configs. Nothing is downloaded.
trainer:
  precision: bf16-mixed
  accelerator: gpu
model:
  vla:
    llm:
      model_type: qwen3
      pretrained_path: null
      train_mode: lora
      lora_targets: [q_proj, k_proj, v_proj, o_proj]
      lora: {rank: 16, alpha: 32, dropout: 0.05}
      config:
        hidden_size: 1024
        intermediate_size: 3072
        num_hidden_layers: 28
        num_attention_heads: 16
        num_key_value_heads: 8
        head_dim: 128
        vocab_size: 151936
        max_position_embeddings: 40960
        rope_theta: 1000000
        tie_word_embeddings: true
    vision:
      enabled: true
      pool_grid: [4, 8]
      tower:
        model_type: siglip_vision_model
        pretrained_path: null
        train_mode: lora
        lora_targets: [q_proj, k_proj, v_proj, out_proj]
        lora: {rank: 16, alpha: 32, dropout: 0.05}
        config:
          hidden_size: 768
          intermediate_size: 3072
          num_hidden_layers: 12
          num_attention_heads: 12
          image_size: 224
          patch_size: 16
    decoder:
      d_model: 256
      layers: 4
      heads: 8
  optim:
    lr: 2.0e-4
    reference_batch_size: 64
    # The pretrained vision tower adapts slower than the rest (LoRA on a pretrained SigLIP).
    lr_multipliers: {vla.vision: 0.1}
data:
  init_args:
    batch_size: 8
    world:
      image_height: 480
      image_width: 960
