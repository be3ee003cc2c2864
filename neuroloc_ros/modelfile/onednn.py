"""Single frames on the CPU: a frozen float32 module's convolutions as prepacked, fused oneDNN calls.

For one small image, PyTorch's `conv2d` picks its own im2col path over oneDNN (for batch 1 and
inputs under 20,480 elements: ResNet's deeper stages at 96-256 px), and oneDNN, where it runs,
reorders the weights on every call. `fuse_convolutions` rewrites a copy of the frozen graph:
every `conv2d` (with the `relu` after it, or the residual `add` + `relu`) becomes one
`mkldnn::_convolution_pointwise` call whose weights were reordered once, here, into the blocked
layout oneDNN picks for that convolution's input at batch 1 (the shapes follow from the model's
input size through the graph). On a 2-core AVX2 EPYC a ResNet18 at 96 px runs 22 instead of 28 ms.

The copy is only for single frames (for batches plain `conv2d` takes oneDNN itself, and weights
laid out for one frame are slower there) and only while the Hebbian storage is fixed (the copy
has its own). These are PyTorch's internal operators (the ones its inductor compiler emits for the
CPU); where they are missing, or the rewritten graph is not the ResNet pattern expected, there is
no copy, and `Localizer` also checks the copy's outputs against the module's at load.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from neuroloc_ros.modelfile.torchscript import round_trip

__all__ = ["FUSED_OPERATOR", "fuse_convolutions"]

FUSED_OPERATOR = "mkldnn::_convolution_pointwise"

_CONV = """
graph(%x, %w, %b, %stride, %pad, %dil, %groups):
    %y = aten::conv2d(%x, %w, %b, %stride, %pad, %dil, %groups)
    return (%y)"""
_CONV_RELU = """
graph(%x, %w, %b, %stride, %pad, %dil, %groups):
    %c = aten::conv2d(%x, %w, %b, %stride, %pad, %dil, %groups)
    %y = aten::relu_(%c)
    return (%y)"""
_CONV_ADD_RELU = """
graph(%x, %w, %b, %stride, %pad, %dil, %groups, %other, %alpha):
    %c = aten::conv2d(%x, %w, %b, %stride, %pad, %dil, %groups)
    %s = aten::add(%c, %other, %alpha)
    %y = aten::relu_(%s)
    return (%y)"""
_UNARY = """
graph(%x, %w, %b, %stride, %pad, %dil, %groups):
    %attr : str = prim::Constant[value="{attr}"]()
    %scalars : Scalar?[] = prim::ListConstruct()
    %algorithm : str? = prim::Constant()
    %y = mkldnn::_convolution_pointwise(%x, %w, %b, %pad, %stride, %dil, %groups, %attr, %scalars, %algorithm)
    return (%y)"""
_BINARY = """
graph(%x, %w, %b, %stride, %pad, %dil, %groups, %other, %alpha):
    %add : str = prim::Constant[value="add"]()
    %relu : str = prim::Constant[value="relu"]()
    %none : Scalar? = prim::Constant()
    %scalars : Scalar?[] = prim::ListConstruct()
    %algorithm : str? = prim::Constant()
    %y = mkldnn::_convolution_pointwise(%x, %other, %w, %b, %pad, %stride, %dil, %groups, %add, %none,
                                        %relu, %scalars, %algorithm)
    return (%y)"""
_REWRITES = (  # the longest pattern first, so that a conv2d is fused with the most it can take
    (_CONV_ADD_RELU, _BINARY),
    (_CONV_RELU, _UNARY.format(attr="relu")),
    (_CONV, _UNARY.format(attr="none")),
)
_SAME_SHAPE = frozenset({"aten::relu", "aten::relu_", "aten::contiguous", "aten::add", "aten::add_"})
_WEIGHT_INPUT = {10: 1, 13: 2}
"""Position of the weight among the inputs of the unary (10 inputs) and binary (13) overloads."""


def fuse_convolutions(module: torch.jit.ScriptModule, input_size: int) -> torch.jit.ScriptModule | None:
    """A copy of frozen `module` with fused, prepacked convolutions for one frame; None where not possible.

    `input_size`: the side S of the network's (1, 3, S, S) input. None when the operators are
    missing, the graph has no conv2d or one inside a nested block, or a convolution's input shape
    cannot be followed (the walk knows the ops of a ResNet: convolutions, max_pool2d, relu, add,
    contiguous; the first convolution must read the 3-channel image).
    """
    if not torch.backends.mkldnn.is_available() or not hasattr(torch.ops.mkldnn, "_convolution_pointwise"):
        return None
    copy = round_trip(module)  # its own graph to rewrite
    graph = copy.graph
    if not graph.findAllNodes("aten::conv2d"):
        return None
    # The fused add has no alpha: its pattern is used only where every add after a conv2d has alpha 1.
    rewrites = _REWRITES if _residual_adds_plain(graph) else _REWRITES[1:]
    for pattern, replacement in rewrites:
        torch._C._jit_pass_custom_pattern_based_rewrite_graph(pattern, replacement, graph)
    top_level = [n for n in graph.nodes() if n.kind() == FUSED_OPERATOR]
    if graph.findAllNodes("aten::conv2d") or len(top_level) != len(graph.findAllNodes(FUSED_OPERATOR)):
        return None  # a convolution in a nested block, or of another form: leave the module as it is
    convolutions = _convolutions(graph, input_size)
    if convolutions is None:
        return None
    for convolution in convolutions:
        _prepack(graph, convolution)
    torch._C._jit_pass_dce(graph)
    return copy


def _residual_adds_plain(graph: Any) -> bool:
    """Whether every `aten::add` of a conv2d's output adds a tensor with alpha 1, as the fused op does."""
    adds = [list(n.inputs()) for n in graph.findAllNodes("aten::add")]
    return all(
        inputs[1].type().kind() == "TensorType" and _constant(inputs[2]) == 1
        for inputs in adds
        if inputs[0].node().kind() == "aten::conv2d"
    )


def _constant(value: Any) -> Any:
    """The value of a graph value made by prim::Constant (or a list of them), else None."""
    node = value.node()
    if node.kind() == "prim::Constant":
        return node.output().toIValue()
    if node.kind() == "prim::ListConstruct":
        items = [_constant(v) for v in node.inputs()]
        return None if None in items else items
    return None


class _Convolution(NamedTuple):
    """A fused node, where its weight is among its inputs, its constants, and its input's (1, C, H, W)."""

    node: Any
    index: int
    weight: torch.Tensor
    params: list[Any]  # padding, stride, dilation, groups
    shape: list[int]


def _convolutions(graph: Any, size: int) -> list[_Convolution] | None:
    """Every fused convolution, in order, with its input's shape; None if one is unknown.

    The first convolution reads the (1, 3, S, S) image; spatial sizes then follow through the
    convolutions, max_pool2d and the ops that keep them (relu, add, contiguous).
    """
    spatial: dict[int, tuple[int, int]] = {}
    found: list[_Convolution] = []
    for node in graph.nodes():
        kind, inputs = node.kind(), list(node.inputs())
        if kind == FUSED_OPERATOR:
            index = _WEIGHT_INPUT.get(len(inputs))
            if index is None:
                return None
            weight = _constant(inputs[index])
            params = [_constant(v) for v in inputs[index + 2 : index + 6]]
            if not isinstance(weight, torch.Tensor) or weight.dim() != 4 or None in params:
                return None
            padding, stride, dilation, groups = params
            channels = weight.shape[1] * groups
            here = spatial.get(inputs[0].unique())
            if here is None and not found and channels == 3:
                here = (size, size)  # the network's input image
            if here is None:
                return None
            found.append(_Convolution(node, index, weight, params, [1, channels, *here]))
            window = (stride, padding, dilation)
            spatial[node.output().unique()] = _window(here, weight.shape[2:], window, False)
        elif kind == "aten::max_pool2d":
            here = spatial.get(inputs[0].unique())
            kernel, stride, padding, dilation, ceil = (_constant(v) for v in inputs[1:6])
            if here is not None and None not in (kernel, stride, padding, dilation, ceil):
                window = (stride or kernel, padding, dilation)  # an empty stride is the kernel's
                spatial[node.output().unique()] = _window(here, kernel, window, ceil)
        elif kind in _SAME_SHAPE:
            here = next((spatial[v.unique()] for v in inputs if v.unique() in spatial), None)
            if here is not None:
                spatial[node.output().unique()] = here
    return found or None


def _window(size: tuple[int, int], kernel: Any, window: tuple[Any, Any, Any], ceil: bool) -> tuple[int, int]:
    """The output (H, W) of a convolution or pooling `kernel` with (stride, padding, dilation) over `size`."""
    kernel, stride, padding, dilation = (_pair(v) for v in (kernel, *window))
    out = []
    for i in range(2):
        span = size[i] + 2 * padding[i] - dilation[i] * (kernel[i] - 1) - 1
        steps = -(-span // stride[i]) if ceil else span // stride[i]
        out.append(steps + 1)
    return out[0], out[1]


def _pair(value: Any) -> list[int]:
    """An int or a one- or two-element list as [height, width]."""
    items = [value] if isinstance(value, int) else list(value)
    return items * 2 if len(items) == 1 else items


def _prepack(graph: Any, convolution: _Convolution) -> None:
    """Replace the node's weight by a constant in oneDNN's blocked layout for inputs of its shape."""
    weight = convolution.weight.contiguous(memory_format=torch.channels_last)
    packed = torch.ops.mkldnn._reorder_convolution_weight(weight, *convolution.params, convolution.shape)
    constant = graph.create("prim::Constant")
    constant.t_("value", packed)
    constant.output().setType(torch._C.TensorType.get())
    constant.insertBefore(convolution.node)
    convolution.node.replaceInput(convolution.index, constant.output())
