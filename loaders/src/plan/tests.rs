use super::*;

/// The tensor list exactly as `layout::expected_tensors` wrote it out by
/// hand before the plan existed (names and shapes), kept here to show the
/// plan changed nothing.
fn legacy_expected_tensors(cfg: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    let mut push = |name: String, shape: &[usize]| out.push((name, shape.to_vec()));
    let bn = |push: &mut dyn FnMut(String, &[usize]), prefix: &str, c: usize| {
        for part in ["weight", "bias", "running_mean", "running_var"] {
            push(format!("{prefix}.{part}"), &[c]);
        }
    };
    let mamba = |push: &mut dyn FnMut(String, &[usize]), p: &str| {
        let (d, di, n, r, k) = (
            cfg.d_model,
            cfg.d_inner(),
            cfg.d_state,
            cfg.dt_rank,
            cfg.d_conv,
        );
        push(format!("{p}.in_proj.weight"), &[2 * di, d]);
        push(format!("{p}.conv1d.weight"), &[di, 1, k]);
        push(format!("{p}.conv1d.bias"), &[di]);
        push(format!("{p}.x_proj.weight"), &[r + 2 * n, di]);
        push(format!("{p}.dt_proj.weight"), &[di, r]);
        push(format!("{p}.dt_proj.bias"), &[di]);
        push(format!("{p}.A_log"), &[di, n]);
        push(format!("{p}.D"), &[di]);
        push(format!("{p}.out_proj.weight"), &[d, di]);
    };
    push("backbone.conv1.weight".into(), &[64, 3, 7, 7]);
    bn(&mut push, "backbone.bn1", 64);
    let mut cin = 64;
    for (stage, &c) in [64, 128, 256, 512].iter().enumerate() {
        for block in 0..2 {
            let p = format!("backbone.layer{}.{block}", stage + 1);
            let block_in = if block == 0 { cin } else { c };
            push(format!("{p}.conv1.weight"), &[c, block_in, 3, 3]);
            bn(&mut push, &format!("{p}.bn1"), c);
            push(format!("{p}.conv2.weight"), &[c, c, 3, 3]);
            bn(&mut push, &format!("{p}.bn2"), c);
            if block == 0 && stage > 0 {
                push(format!("{p}.downsample.0.weight"), &[c, cin, 1, 1]);
                bn(&mut push, &format!("{p}.downsample.1"), c);
            }
        }
        cin = c;
    }
    let d = cfg.d_model;
    let pw = cfg.joints + cfg.forces;
    let l1 = 1 + cfg.history + cfg.image_height.div_ceil(32) * cfg.image_width.div_ceil(32);
    push("image_proj.weight".into(), &[d, 512]);
    push("image_proj.bias".into(), &[d]);
    push("proprio_proj.weight".into(), &[d, pw]);
    push("proprio_proj.bias".into(), &[d]);
    push("latent_proj.weight".into(), &[d, cfg.latent_dim]);
    push("latent_proj.bias".into(), &[d]);
    push("pos_embed".into(), &[l1, d]);
    push("action_queries".into(), &[cfg.chunk, d]);
    for i in 0..cfg.n_encoder_layers {
        push(format!("encoder.{i}.norm.weight"), &[d]);
        push(format!("encoder.{i}.norm.bias"), &[d]);
        mamba(&mut push, &format!("encoder.{i}.mixer"));
    }
    for j in 0..cfg.n_decoder_layers {
        for norm in ["norm_feat", "norm_act"] {
            push(format!("decoder.{j}.{norm}.weight"), &[d]);
            push(format!("decoder.{j}.{norm}.bias"), &[d]);
        }
        mamba(&mut push, &format!("decoder.{j}.mixer"));
    }
    push("head_norm.weight".into(), &[d]);
    push("head_norm.bias".into(), &[d]);
    push("action_head.weight".into(), &[cfg.joints, d]);
    push("action_head.bias".into(), &[cfg.joints]);
    push("norm.proprio_mean".into(), &[pw]);
    push("norm.proprio_std".into(), &[pw]);
    push("norm.action_mean".into(), &[cfg.joints]);
    push("norm.action_std".into(), &[cfg.joints]);
    out
}

fn odd_configs() -> Vec<ModelConfig> {
    let frame = |h, w| ModelConfig {
        image_height: h,
        image_width: w,
        ..ModelConfig::tiny()
    };
    vec![
        frame(1, 1),
        frame(3, 3),
        frame(2, 40),
        frame(40, 2),
        frame(7, 9),
        frame(33, 31),
        ModelConfig {
            d_state: 1,
            d_conv: 1,
            joints: 1,
            forces: 1,
            n_encoder_layers: 3,
            n_decoder_layers: 1,
            ..ModelConfig::tiny().with_d_model(1)
        },
    ]
}

#[test]
fn one_window_formula() {
    assert_eq!(window_out_size(224, 7, 2, 3), Some(112));
    assert_eq!(window_out_size(112, 3, 2, 1), Some(56));
    assert_eq!(window_out_size(7, 3, 1, 1), Some(7));
    assert_eq!(window_out_size(7, 1, 2, 0), Some(4));
    assert_eq!(window_out_size(1, 7, 2, 3), Some(1));
    // Padded input smaller than the kernel, or a zero stride.
    assert_eq!(window_out_size(0, 7, 2, 3), None);
    assert_eq!(window_out_size(1, 5, 1, 1), None);
    assert_eq!(window_out_size(9, 3, 0, 1), None);
    // A huge side neither wraps nor panics.
    assert_eq!(window_out_size(usize::MAX, 7, 2, 3), Some(1 << 63));
    assert_eq!(window_out_size(usize::MAX, 1, 1, 1), None);
    assert_eq!(STEM_WINDOW.out_hw(240, 320), Some((120, 160)));
}

#[test]
fn paper_224_walk() {
    let b = BackbonePlan::new(224, 224).unwrap();
    assert_eq!(b.frame, MapShape::new(224, 224, 3));
    assert_eq!(b.stem.output, MapShape::new(112, 112, 64));
    assert_eq!(b.pool.output, MapShape::new(56, 56, 64));
    let stage_out: Vec<MapShape> = b.blocks.iter().map(|blk| blk.output).collect();
    assert_eq!(
        stage_out,
        [
            (56, 64),
            (56, 64),
            (28, 128),
            (28, 128),
            (14, 256),
            (14, 256),
            (7, 512),
            (7, 512)
        ]
        .map(|(s, c)| MapShape::new(s, s, c))
    );
    assert_eq!(b.output, MapShape::new(7, 7, FEATURE_CHANNELS));
}

#[test]
fn residual_structure() {
    let b = BackbonePlan::new(240, 320).unwrap();
    assert_eq!(b.blocks.len(), 8);
    assert_eq!(b.convs().count(), 1 + 8 * 2 + 3);
    for blk in &b.blocks {
        let first_of_strided = blk.id.index == 0 && blk.id.stage > 0;
        assert_eq!(blk.downsample.is_some(), first_of_strided, "{:?}", blk.id);
        assert_eq!(
            blk.conv1.window.stride,
            if first_of_strided { 2 } else { 1 }
        );
        assert_eq!(blk.conv1.input, blk.input);
        assert_eq!(blk.conv2.input, blk.conv1.output);
        assert_eq!(blk.output, blk.conv2.output);
        assert!(blk.conv2.adds_residual() && blk.conv2.relu());
        if let Some(ds) = &blk.downsample {
            assert_eq!((ds.input, ds.output), (blk.input, blk.output));
            assert_eq!(ds.window, DOWNSAMPLE_WINDOW);
            assert!(!ds.relu());
            assert_eq!(
                ds.conv_prefix(),
                format!("{}.downsample.0", blk.id.prefix())
            );
            assert_eq!(ds.bn_prefix(), format!("{}.downsample.1", blk.id.prefix()));
        } else {
            assert_eq!(blk.input, blk.output);
        }
    }
    // Each convolution reads the map the one before it produced.
    let chain: Vec<_> = b
        .blocks
        .windows(2)
        .map(|w| (w[0].output, w[1].input))
        .collect();
    assert!(chain.iter().all(|(a, b)| a == b));
    assert_eq!(b.blocks[0].input, b.pool.output);
}

#[test]
fn feature_grid_is_ceil_of_a_32nd_for_every_side() {
    // MODEL.md: Hf = ceil(H/32), Wf = ceil(W/32), odd sides included.
    for n in 1..=600 {
        assert_eq!(BackbonePlan::output_side(n), n.div_ceil(32), "side {n}");
    }
    assert_eq!(BackbonePlan::output_side(0), 0);
    let b = BackbonePlan::new(7, 9).unwrap();
    assert_eq!((b.stem.output.h, b.stem.output.w), (4, 5));
    assert_eq!((b.pool.output.h, b.pool.output.w), (2, 3));
    assert_eq!((b.output.h, b.output.w), (1, 1));
}

#[test]
fn a_one_pixel_frame_is_one_pixel_all_the_way() {
    let b = BackbonePlan::new(1, 1).unwrap();
    assert!(b.activations().all(|a| (a.h, a.w) == (1, 1)));
    assert_eq!(b.output, MapShape::new(1, 1, 512));
    // The largest activation of a tiny frame is the last stage's, not the stem's.
    assert_eq!(b.largest_activation().unwrap(), 512);
    // The largest padded input: layer4's conv2, 3×3×512.
    assert_eq!(b.largest_padded_input().unwrap(), 3 * 3 * 512);
    assert!(matches!(
        BackbonePlan::new(0, 5),
        Err(ConfigError::OutOfRange {
            key: "image_height",
            ..
        })
    ));
    assert!(BackbonePlan::new(5, 0).is_err());
}

#[test]
fn paper_and_tiny_sizes_match_model_md() {
    let p = ModelPlan::new(&ModelConfig::paper()).unwrap();
    assert_eq!((p.dims.feat_h, p.dims.feat_w), (8, 10));
    assert_eq!((p.dims.l1, p.dims.l2), (111, 131));
    assert_eq!((p.dims.d_inner, p.dims.x_proj_width), (1024, 32 + 2 * 16));
    assert_eq!(p.dims.proprio_width, 36);
    assert_eq!((p.encoder.len(), p.decoder.len()), (4, 6));
    assert_eq!(p.backbone.output, MapShape::new(8, 10, 512));
    assert_eq!(p.tokens.grid, (8, 10));
    assert_eq!(p.encoder[3].mixer.name, "encoder.3.mixer");
    assert_eq!((p.decoder[5].len, p.decoder[5].prefix_len), (131, 111));
    assert_eq!(p.decoder[0].norm_act.rows, 20);
    let t = ModelPlan::new(&ModelConfig::tiny()).unwrap();
    assert_eq!((t.dims.feat_h, t.dims.feat_w), (2, 3));
    assert_eq!((t.dims.l1, t.dims.l2), (1 + 4 + 6, 1 + 4 + 6 + 5));
}

#[test]
fn stages_have_the_fixture_names_and_shapes() {
    let p = ModelPlan::new(&ModelConfig::paper_with_d_model(256)).unwrap();
    let got: Vec<(&str, Vec<usize>)> = p.stages.iter().map(|s| (s.name, s.shape.clone())).collect();
    assert_eq!(
        got,
        vec![
            ("features", vec![8, 10, 512]),
            ("tokens", vec![111, 256]),
            ("encoded", vec![111, 256]),
            ("action_tokens", vec![20, 256]),
            ("actions_norm", vec![20, 6]),
            ("actions", vec![20, 6]),
        ]
    );
    assert_eq!(p.stage("encoded").unwrap().phase, Phase::Encoder);
    assert_eq!(p.stage("actions").unwrap().len(), 120);
    assert!(p.stage("logits").is_none());
}

#[test]
fn buffers_of_the_paper_model() {
    let p = ModelPlan::new(&ModelConfig::paper()).unwrap();
    let b = p.buffers;
    assert_eq!(b.frame, 240 * 320 * 3);
    assert_eq!(b.largest_activation, 120 * 160 * 64);
    // layer1's 60×80×64 inputs with a one-pixel border.
    assert_eq!(b.largest_padded_input, 62 * 82 * 64);
    assert_eq!(b.features, 80 * 512);
    assert_eq!(b.sequence, 131 * 512);
    assert_eq!(b.mamba.xz, 131 * 2048);
    assert_eq!(b.mamba.x_dbl, 131 * 64);
    let floats = 240 * 320 * 3
        + 4 * 120 * 160 * 64
        + 80 * 512
        + 30 * 36
        + 2 * 131 * 512
        + 131 * 6 * 1024
        + 131 * 64
        + 2 * 20 * 6;
    assert_eq!(
        (b.activation_floats, b.activation_bytes),
        (floats, 4 * floats)
    );
}

#[test]
fn the_tensor_list_is_unchanged() {
    let mut configs = vec![
        ModelConfig::paper(),
        ModelConfig::tiny(),
        ModelConfig::paper_with_d_model(256),
    ];
    configs.extend(odd_configs());
    for cfg in configs {
        let plan = ModelPlan::new(&cfg).unwrap();
        let listed: Vec<(String, Vec<usize>)> = plan
            .tensors()
            .into_iter()
            .map(|t| (t.name, t.shape))
            .collect();
        assert_eq!(listed, legacy_expected_tensors(&cfg), "{cfg:?}");
        let total: usize = plan
            .tensors()
            .iter()
            .map(|t| t.checked_len().unwrap())
            .sum();
        assert_eq!(plan.parameters, total, "{cfg:?}");
    }
}

#[test]
fn roles_follow_the_names() {
    let plan = ModelPlan::new(&ModelConfig::tiny()).unwrap();
    for t in plan.tensors() {
        let leaf = t.name.rsplit('.').next().unwrap();
        let ok = match t.role {
            TensorRole::ConvWeight => t.shape.len() == 4 && t.name.starts_with("backbone."),
            TensorRole::BnWeight { residual_branch } => {
                leaf == "weight" && residual_branch == t.name.contains(".bn2.")
            }
            TensorRole::BnBias => leaf == "bias" && t.name.starts_with("backbone."),
            TensorRole::BnMean => leaf == "running_mean",
            TensorRole::BnVar => leaf == "running_var",
            TensorRole::NormWeight => leaf == "weight" && t.name.contains("norm"),
            TensorRole::NormBias => leaf == "bias" && t.name.contains("norm"),
            TensorRole::DtProjBias => t.name.ends_with("dt_proj.bias"),
            TensorRole::DtProjWeight => t.name.ends_with("dt_proj.weight"),
            TensorRole::ALog => leaf == "A_log",
            TensorRole::Skip => leaf == "D",
            TensorRole::LinearWeight => leaf == "weight" && t.shape.len() == 2,
            TensorRole::LinearBias => leaf == "bias",
            TensorRole::Conv1dWeight => t.name.ends_with("conv1d.weight"),
            TensorRole::Conv1dBias => t.name.ends_with("conv1d.bias"),
            TensorRole::PosEmbed => t.name == "pos_embed",
            TensorRole::ActionQueries => t.name == "action_queries",
            TensorRole::ProprioMean => t.name == "norm.proprio_mean",
            TensorRole::ProprioStd => t.name == "norm.proprio_std",
            TensorRole::ActionMean => t.name == "norm.action_mean",
            TensorRole::ActionStd => t.name == "norm.action_std",
        };
        assert!(ok, "{} has role {:?}", t.name, t.role);
    }
}

#[test]
fn resnet18_parameter_count() {
    let b = BackbonePlan::new(240, 320).unwrap();
    let n: usize = b.tensors().iter().map(|t| t.checked_len().unwrap()).sum();
    // torchvision resnet18 without fc: 11,176,512 parameters incl. BN
    // weight/bias; plus running stats (2 per BN channel = 9,600).
    assert_eq!(n, 11_176_512 + 9_600);
}

#[test]
fn an_invalid_config_has_no_plan() {
    let cfg = ModelConfig {
        n_encoder_layers: 1_000_000_000_000,
        ..ModelConfig::tiny()
    };
    assert!(matches!(
        ModelPlan::new(&cfg),
        Err(ConfigError::OutOfRange {
            key: "n_encoder_layers",
            ..
        })
    ));
    // The derived sizes never build a block list, so they answer at once.
    let sizes = cfg.derived().unwrap();
    assert!(sizes.parameters > 1_000_000_000_000);
}

#[test]
fn each_step_declares_the_stage_it_ends() {
    let p = ModelPlan::new(&ModelConfig::tiny()).unwrap();
    let declared = [
        BackbonePlan::STAGE,
        TokenPlan::STAGE,
        EncoderStep::STAGE,
        DecoderStep::STAGE,
        HeadPlan::STAGES[0],
        HeadPlan::STAGES[1],
    ];
    assert_eq!(declared, StageId::ALL);
    for (stage, id) in p.stages.iter().zip(StageId::ALL) {
        assert_eq!((stage.id, stage.name), (id, id.name()));
        assert_eq!(p.stage_of(id), Some(stage));
    }
}

/// The FLOP model `bench` had before each step declared its cost: the
/// convolutions; the token projections and the encoder's Mamba layers
/// (projections, causal conv1d, scan); the decoder's and the action head.
fn legacy_bench_flops(plan: &ModelPlan) -> [f64; 3] {
    let macs: usize = plan.backbone.convs().map(|c| c.macs()).sum();
    let dm = &plan.dims;
    let (d, di, n, r) = (dm.d_model, dm.d_inner, dm.d_state, dm.dt_rank);
    let mamba = |m: &MambaStep| {
        let per_token = d * 2 * di + di * (r + 2 * n) + r * di + di * d + di * dm.d_conv;
        (m.len * (per_token + 2 * di * n)) as f64
    };
    let t = &plan.tokens;
    let tokens: usize = [&t.latent_proj, &t.proprio_proj, &t.image_proj]
        .map(LinearStep::macs)
        .iter()
        .sum();
    let encoder = tokens as f64 + plan.encoder.iter().map(|e| mamba(&e.mixer)).sum::<f64>();
    let decoder = plan.decoder.iter().map(|b| mamba(&b.mixer)).sum::<f64>()
        + plan.head.action_head.macs() as f64;
    [2.0 * macs as f64, 2.0 * encoder, 2.0 * decoder]
}

#[test]
fn step_costs_add_up_to_the_flops_bench_reported() {
    let mut configs = vec![ModelConfig::paper(), ModelConfig::tiny()];
    configs.extend(odd_configs());
    for cfg in configs {
        let plan = ModelPlan::new(&cfg).unwrap();
        let c = plan.cost();
        let got = [c.backbone.flops, c.encoder.flops, c.decoder.flops];
        assert_eq!(got, legacy_bench_flops(&plan), "{cfg:?}");
        assert_eq!(c.total().flops, got.iter().sum::<f64>());
        // Every parameter is moved at least once.
        assert!(c.total().bytes >= 4.0 * plan.parameters as f64, "{cfg:?}");
    }
}

#[test]
fn a_mamba_step_takes_and_checks_its_own_nine_tensors() {
    let cfg = ModelConfig::tiny();
    let w = crate::init::random_weights(&cfg, 7, crate::DType::F32).unwrap();
    let plan = ModelPlan::new(&cfg).unwrap();
    let step = &plan.encoder[0].mixer;
    step.check(&w.encoder[0].mixer).unwrap();
    // Another block's layer of the same shape passes; a bias where the
    // plan has none is named by the weight it sits beside.
    step.check(&w.encoder[1].mixer).unwrap();
    let mut m = w.encoder[0].mixer.clone();
    m.x_proj.bias = Some(m.dt_proj.weight.clone());
    let e = step.check(&m).unwrap_err();
    assert_eq!(e.tensor, "encoder.0.mixer.x_proj.weight");
    let mut m = w.encoder[0].mixer.clone();
    m.conv1d_weight.shape.push(1);
    assert_eq!(
        step.check(&m).unwrap_err().tensor,
        "encoder.0.mixer.conv1d.weight"
    );
}

#[test]
fn each_tensor_counts_in_the_part_whose_step_lists_it() {
    // The part `inspect` showed when it was read off the name's root.
    fn by_name(name: &str) -> Part {
        match name.split('.').next().unwrap_or("") {
            "backbone" => Part::Backbone,
            "encoder" => Part::Encoder,
            "decoder" => Part::Decoder,
            "head_norm" | "action_head" => Part::Head,
            "norm" => Part::Normalization,
            _ => Part::Tokens,
        }
    }
    for cfg in [ModelConfig::paper(), ModelConfig::tiny()] {
        let plan = ModelPlan::new(&cfg).unwrap();
        for (part, t) in plan.tensors_by_part() {
            assert_eq!(part, by_name(&t.name), "{}", t.name);
        }
    }
}
