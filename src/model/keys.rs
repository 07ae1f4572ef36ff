//! The checkpoint's key paths, block by block, written once for both backends: each
//! block family has a struct of its modules' sub-builders, made from the builder rooted at
//! the block's prefix, and each backend's `new(vb, ..)` takes its modules from there. The
//! paths are the PyTorch `state_dict`'s own, `nn.Sequential` indices included
//! (`ds_0.gc.mlp1.left.4.weight`), so no renaming table exists (docs/architecture.md gives
//! each block's keys).

use candle_core::{Result, Shape, Tensor};
use candle_nn::VarBuilder;

/// One tensor of a block's own (not of a sub-module), e.g. Interaction's `gamma`.
pub struct Param<'a> {
    vb: VarBuilder<'a>,
    name: &'static str,
}

impl Param<'_> {
    /// The tensor, checked to have `shape`.
    pub fn get(&self, shape: impl Into<Shape>) -> Result<Tensor> {
        self.vb.get(shape, self.name)
    }
}

/// A convolution and the eval batch norm after it, two entries of one `nn.Sequential`
/// (folded into one convolution at load).
pub struct ConvBn<'a> {
    pub conv: VarBuilder<'a>,
    pub bn: VarBuilder<'a>,
}

impl<'a> ConvBn<'a> {
    /// Entries `conv` and `bn` of the sequence at `seq`.
    fn at(seq: &VarBuilder<'a>, conv: usize, bn: usize) -> Self {
        Self {
            conv: seq.pp(conv),
            bn: seq.pp(bn),
        }
    }
}

/// ResNetBlock: `left.0` conv, `left.1` IN, `left.2` BN, `left.3` ReLU, `left.4` conv,
/// `left.5` IN, `left.6` BN, and the shortcut conv `right.0` (present in the checkpoint
/// even where the shortcut is the identity).
pub struct ResNetBlock<'a> {
    pub conv0: VarBuilder<'a>,
    pub bn2: VarBuilder<'a>,
    pub conv4: VarBuilder<'a>,
    pub bn6: VarBuilder<'a>,
    pub right: VarBuilder<'a>,
}

impl<'a> ResNetBlock<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let left = vb.pp("left");
        Self {
            conv0: left.pp(0),
            bn2: left.pp(2),
            conv4: left.pp(4),
            bn6: left.pp(6),
            right: vb.pp("right").pp(0),
        }
    }
}

/// A sequence of ResNet blocks (`res_module1`, `res_module2`): block `i` under `i`.
pub fn resnet_stack_block<'a>(vb: &VarBuilder<'a>, i: usize) -> VarBuilder<'a> {
    vb.pp(i)
}

/// AFF: `local_att` = conv, BN, ReLU, conv, BN; `global_att` = average pool, conv, BN,
/// ReLU, conv, BN.
pub struct Aff<'a> {
    pub local0: ConvBn<'a>,
    pub local3: ConvBn<'a>,
    pub global1: ConvBn<'a>,
    pub global4: ConvBn<'a>,
}

impl<'a> Aff<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let (l, g) = (vb.pp("local_att"), vb.pp("global_att"));
        Self {
            local0: ConvBn::at(&l, 0, 1),
            local3: ConvBn::at(&l, 3, 4),
            global1: ConvBn::at(&g, 1, 2),
            global4: ConvBn::at(&g, 4, 5),
        }
    }
}

/// Interaction: `attq`, `attk`, `attv` and `conv`, each a (conv, BN) sequence, and the
/// residual's scale `gamma`.
pub struct Interaction<'a> {
    pub attq: ConvBn<'a>,
    pub attk: ConvBn<'a>,
    pub attv: ConvBn<'a>,
    pub conv: ConvBn<'a>,
    pub gamma: Param<'a>,
}

impl<'a> Interaction<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let seq = |name: &str| ConvBn::at(&vb.pp(name), 0, 1);
        Self {
            attq: seq("attq"),
            attk: seq("attk"),
            attv: seq("attv"),
            conv: seq("conv"),
            gamma: Param {
                vb: vb.clone(),
                name: "gamma",
            },
        }
    }
}

/// A pre-activation unit (IN, BN, ReLU, conv) at entries `bn` and `conv` of a sequence;
/// a `conv_group` is one at `1` and `3` (`0` IN, `2` ReLU).
pub struct ConvGroup<'a> {
    pub bn: VarBuilder<'a>,
    pub conv: VarBuilder<'a>,
}

impl<'a> ConvGroup<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        Self::at(vb, 1, 3)
    }

    /// Entries `bn` and `conv` of the sequence at `seq`.
    pub fn at(seq: &VarBuilder<'a>, bn: usize, conv: usize) -> Self {
        Self {
            bn: seq.pp(bn),
            conv: seq.pp(conv),
        }
    }
}

/// The Order-Aware filter (OANet's `OAFilter`, GCGT's side path): `conv1` = IN, BN,
/// ReLU, conv, transpose; `conv2` = BN, ReLU, conv over the clusters; `conv3` =
/// transpose, IN, BN, ReLU, conv.
pub struct OaFilter<'a> {
    pub conv1: ConvGroup<'a>,
    pub conv2_bn: VarBuilder<'a>,
    pub conv2_conv: VarBuilder<'a>,
    pub conv3: ConvGroup<'a>,
}

impl<'a> OaFilter<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let conv2 = vb.pp("conv2");
        Self {
            conv1: ConvGroup::at(&vb.pp("conv1"), 1, 3),
            conv2_bn: conv2.pp(0),
            conv2_conv: conv2.pp(2),
            conv3: ConvGroup::at(&vb.pp("conv3"), 2, 4),
        }
    }
}

/// GCET (`ds_*.gc`): `conv` = (1,3)/3 conv, BN, ReLU, (1,3) conv, BN, ReLU; the ResNet
/// blocks `change1`, `mlp1`, `change2`; four `conv_group`s, four Interactions, three AFFs.
pub struct Gcet<'a> {
    pub conv0: ConvBn<'a>,
    pub conv3: ConvBn<'a>,
    pub change1: VarBuilder<'a>,
    pub mlp1: VarBuilder<'a>,
    pub change2: VarBuilder<'a>,
    pub conv_group1: VarBuilder<'a>,
    pub conv_group2: VarBuilder<'a>,
    pub conv_group3: VarBuilder<'a>,
    pub conv_group4: VarBuilder<'a>,
    pub inter1: VarBuilder<'a>,
    pub inter2: VarBuilder<'a>,
    pub intra1: VarBuilder<'a>,
    pub intra2: VarBuilder<'a>,
    pub aff1: VarBuilder<'a>,
    pub aff2: VarBuilder<'a>,
    pub aff3: VarBuilder<'a>,
}

impl<'a> Gcet<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let conv = vb.pp("conv");
        Self {
            conv0: ConvBn::at(&conv, 0, 1),
            conv3: ConvBn::at(&conv, 3, 4),
            change1: vb.pp("change1"),
            mlp1: vb.pp("mlp1"),
            change2: vb.pp("change2"),
            conv_group1: vb.pp("conv_group1"),
            conv_group2: vb.pp("conv_group2"),
            conv_group3: vb.pp("conv_group3"),
            conv_group4: vb.pp("conv_group4"),
            inter1: vb.pp("inter1"),
            inter2: vb.pp("inter2"),
            intra1: vb.pp("intra1"),
            intra2: vb.pp("intra2"),
            aff1: vb.pp("aff1"),
            aff2: vb.pp("aff2"),
            aff3: vb.pp("aff3"),
        }
    }
}

/// GCGT's transformer layer (`gsg.transformer`): `attention.attention.proj_{q,k,v}`,
/// `attention.linear`, `attention.norm`, `output.expand`, `output.squeeze`, `output.norm`.
pub struct TransformerLayer<'a> {
    pub proj_q: VarBuilder<'a>,
    pub proj_k: VarBuilder<'a>,
    pub proj_v: VarBuilder<'a>,
    pub linear: VarBuilder<'a>,
    pub norm: VarBuilder<'a>,
    pub expand: VarBuilder<'a>,
    pub squeeze: VarBuilder<'a>,
    pub out_norm: VarBuilder<'a>,
}

impl<'a> TransformerLayer<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let att = vb.pp("attention");
        let proj = att.pp("attention");
        let out = vb.pp("output");
        Self {
            proj_q: proj.pp("proj_q"),
            proj_k: proj.pp("proj_k"),
            proj_v: proj.pp("proj_v"),
            linear: att.pp("linear"),
            norm: att.pp("norm"),
            expand: out.pp("expand"),
            squeeze: out.pp("squeeze"),
            out_norm: out.pp("norm"),
        }
    }
}

/// GCGT (`ds_*.gsg`): the transformer layer, three `conv_group`s, the side path (an
/// Order-Aware filter whose `conv1`, `conv2`, `conv3` sit at the block's top level), and
/// two AFFs.
pub struct Gcgt<'a> {
    pub transformer: VarBuilder<'a>,
    pub conv_group1: VarBuilder<'a>,
    pub conv_group2: VarBuilder<'a>,
    pub conv_group3: VarBuilder<'a>,
    pub side: VarBuilder<'a>,
    pub aff1: VarBuilder<'a>,
    pub aff2: VarBuilder<'a>,
}

impl<'a> Gcgt<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        Self {
            transformer: vb.pp("transformer"),
            conv_group1: vb.pp("conv_group1"),
            conv_group2: vb.pp("conv_group2"),
            conv_group3: vb.pp("conv_group3"),
            side: vb.clone(),
            aff1: vb.pp("aff1"),
            aff2: vb.pp("aff2"),
        }
    }
}

/// A DS block (`ds_0`, `ds_1`): the embedding `conv` (conv, BN), `res_module1`, GCET
/// `gc`, `res_module2`, GCGT `gsg`, and the score heads `linear_0`, `linear_1`.
pub struct DsBlock<'a> {
    pub conv: ConvBn<'a>,
    pub res_module1: VarBuilder<'a>,
    pub gc: VarBuilder<'a>,
    pub res_module2: VarBuilder<'a>,
    pub gsg: VarBuilder<'a>,
    pub linear_0: VarBuilder<'a>,
    pub linear_1: VarBuilder<'a>,
}

impl<'a> DsBlock<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        Self {
            conv: ConvBn::at(&vb.pp("conv"), 0, 1),
            res_module1: vb.pp("res_module1"),
            gc: vb.pp("gc"),
            res_module2: vb.pp("res_module2"),
            gsg: vb.pp("gsg"),
            linear_0: vb.pp("linear_0"),
            linear_1: vb.pp("linear_1"),
        }
    }
}

/// The whole network: the DS blocks `ds_0`, `ds_1` and the eight-point head `linear`.
pub struct GctNet<'a> {
    pub ds_0: VarBuilder<'a>,
    pub ds_1: VarBuilder<'a>,
    pub linear: VarBuilder<'a>,
}

impl<'a> GctNet<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        Self {
            ds_0: vb.pp("ds_0"),
            ds_1: vb.pp("ds_1"),
            linear: vb.pp("linear"),
        }
    }
}

/// OANet's PointCN (docs/oanet.md, "PointCN"): `conv` = two pre-activation units (IN,
/// BN `1`, ReLU, conv `3`; IN, BN `5`, ReLU, conv `7`), and the shortcut conv `shot_cut`
/// where the channel count changes.
pub struct PointCn<'a> {
    pub first: ConvGroup<'a>,
    pub second: ConvGroup<'a>,
    pub shot_cut: VarBuilder<'a>,
}

impl<'a> PointCn<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        let conv = vb.pp("conv");
        Self {
            first: ConvGroup::at(&conv, 1, 3),
            second: ConvGroup::at(&conv, 5, 7),
            shot_cut: vb.pp("shot_cut"),
        }
    }
}

/// One OANet stage (`weights_init`, `weights_iter.{i}`; docs/oanet.md, "Stage"): `conv1`,
/// the pooling `down1.conv` and unpooling `up1.conv` (`conv_group`s), the groups `l1_1`,
/// `l2`, `l1_2` (block `i` under `i`), and the logit head `output`.
pub struct OanBlock<'a> {
    pub conv1: VarBuilder<'a>,
    pub down1: VarBuilder<'a>,
    pub up1: VarBuilder<'a>,
    pub l1_1: VarBuilder<'a>,
    pub l2: VarBuilder<'a>,
    pub l1_2: VarBuilder<'a>,
    pub output: VarBuilder<'a>,
}

impl<'a> OanBlock<'a> {
    pub fn new(vb: &VarBuilder<'a>) -> Self {
        Self {
            conv1: vb.pp("conv1"),
            down1: vb.pp("down1").pp("conv"),
            up1: vb.pp("up1").pp("conv"),
            l1_1: vb.pp("l1_1"),
            l2: vb.pp("l2"),
            l1_2: vb.pp("l1_2"),
            output: vb.pp("output"),
        }
    }
}

/// The OANet stage prefixes: `weights_init`, then `weights_iter.{i}`.
pub fn oanet_stage<'a>(vb: &VarBuilder<'a>, stage: usize) -> VarBuilder<'a> {
    match stage {
        0 => vb.pp("weights_init"),
        i => vb.pp("weights_iter").pp(i - 1),
    }
}

/// The trace and key prefix of OANet stage `stage`.
pub fn oanet_stage_name(stage: usize) -> String {
    match stage {
        0 => "weights_init".into(),
        i => format!("weights_iter.{}", i - 1),
    }
}
