    // The leading members of AttentionParams (attention.wgsl) and AttnBwdParams
    // (attention_backward.wgsl), spliced into both structs: one attention's shape and layout.
    seqs: u32,
    lq: u32,
    lk: u32,
    heads: u32,
    dh: u32,
    scale: f32,
    q_off: u32,
    q_ld: u32,
    k_off: u32,
    v_off: u32,
    kv_ld: u32,
    // rows of the k/v buffer per sequence (0: every sequence shares the same keys)
    kv_seq_rows: u32,
    // 0: no mask; 1: mask[b * mask_seq_stride + j] != 0 means key j is real
    mask_mode: u32,
    mask_seq_stride: u32,
