"""Convert a GCT-Net PyTorch checkpoint to safetensors for the gctnet Rust engine:
the documented command, in front of the converter `gctnet_tools.convert` (python/).

    python convert/convert.py model_best.pth -o gctnet.safetensors [--dtype f32|f16|bf16]
"""

import sys

try:
    from gctnet_tools.convert import main
except ModuleNotFoundError as e:
    if e.name != "gctnet_tools":
        raise
    sys.exit(
        "convert.py: the gctnet_tools package is not installed; from the repository:\n"
        "  pip install -r python/requirements.txt\n"
        "  pip install --no-build-isolation -e python"
    )

if __name__ == "__main__":
    sys.exit(main())
