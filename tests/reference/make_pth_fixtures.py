"""Writes the small PyTorch checkpoints that test `aligndrive convert` (tests/fixtures/pth/).

usage: OMP_NUM_THREADS=1 tests/reference/.venv/bin/python tests/reference/make_pth_fixtures.py [OUT_DIR]

Each `NAME.pth` is written by `torch.save` exactly as a user's checkpoint would be; beside it
`NAME.safetensors` holds what the converter must produce from it: the same names (after the
`state_dict` key / `module.` prefix handling of mmcv's `load_checkpoint`), floats as contiguous
f32, int64 tensors unchanged. Files that must be refused have no companion. Deterministic
(seeded), except `legacy.pth` and `torchscript.pth`, whose bytes vary per run (the legacy format
keys storages by object id); every file is a few KB.
"""
import collections
import io
import os
import sys
import zipfile

import torch
from safetensors.torch import save_file

OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.normpath(os.path.join(
    os.path.dirname(os.path.abspath(__file__)), '..', 'fixtures', 'pth'))


def expected(sd):
    """What the converter must write for state dict `sd`."""
    out = {}
    for k, v in sd.items():
        k = k[len('module.'):] if k.startswith('module.') else k
        out[k] = (v if v.dtype == torch.int64 else v.float()).contiguous().clone()
    return out


def write(name, obj, sd=None, **kw):
    path = os.path.join(OUT, name + '.pth')
    torch.save(obj, path, **kw)
    if sd is not None:
        save_file(expected(sd), os.path.join(OUT, name + '.safetensors'))
    print(f'{path}: {os.path.getsize(path)} bytes')


def tiny_state_dict(g):
    sd = collections.OrderedDict()
    sd['fc.weight'] = torch.randn(3, 4, generator=g)
    sd['fc.bias'] = torch.randn(3, generator=g)
    sd['bn.weight'] = torch.rand(4, generator=g) + 0.5
    sd['bn.bias'] = torch.randn(4, generator=g)
    sd['bn.running_mean'] = torch.randn(4, generator=g)
    sd['bn.running_var'] = torch.rand(4, generator=g) + 0.5
    sd['bn.num_batches_tracked'] = torch.tensor(1234, dtype=torch.int64)
    sd['scale'] = torch.tensor(2.5)  # a 0-d float tensor
    sd['empty'] = torch.zeros(0, 3)
    return sd


def main():
    os.makedirs(OUT, exist_ok=True)
    g = torch.Generator().manual_seed(20261216)

    # mmcv's save_checkpoint layout: meta + state_dict (+ optimizer, whose tensors we skip).
    sd = tiny_state_dict(g)
    sd._metadata = collections.OrderedDict([('', {'version': 1}), ('bn', {'version': 2})])
    opt = {'state': {0: {'step': torch.tensor(3.0), 'exp_avg': torch.randn(3, 4, generator=g)}},
           'param_groups': [{'lr': 2e-4, 'betas': (0.9, 0.999), 'weight_decay': 0.01,
                             'amsgrad': False, 'params': [0]}]}
    meta = {'mmcv_version': '1.7.2', 'time': 'Tue Dec 16 07:00:00 2026', 'epoch': 12,
            'iter': 123456, 'CLASSES': ('car', 'van', 'truck'), 'hook_msgs': {'last_ckpt': None},
            'config': 'model = dict(type="AlignDrive")\n', 'seed': 1 << 40, 'ratio': 0.25,
            'blob': b'\x00\x01binary'}
    write('tiny_mmcv', {'meta': meta, 'state_dict': sd, 'optimizer': opt}, sd)

    # A bare state dict (torch.save(model.state_dict())), with a float64 tensor.
    bare = tiny_state_dict(g)
    bare['double'] = torch.randn(2, 3, generator=g, dtype=torch.float64)
    write('bare', bare, bare)

    # DataParallel-wrapped names: mmcv strips a leading `module.`.
    dp = collections.OrderedDict(('module.' + k, v) for k, v in tiny_state_dict(g).items())
    write('module_prefix', {'state_dict': dp}, dp)

    # Half-precision checkpoints.
    h = collections.OrderedDict((k, v.half() if v.is_floating_point() else v)
                                for k, v in tiny_state_dict(g).items())
    h['inf'] = torch.tensor([65504.0, 1e-7], dtype=torch.float16)  # max and a subnormal
    write('fp16', {'state_dict': h}, h)
    b = collections.OrderedDict((k, v.bfloat16() if v.is_floating_point() else v)
                                for k, v in tiny_state_dict(g).items())
    write('bf16', {'state_dict': b}, b)

    # Views: torch.save writes the whole storage plus offset and strides.
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6) / 7.0
    views = collections.OrderedDict()
    views['transposed'] = base.t()                       # strides (1, 6)
    views['column_slice'] = base[:, 1:4]                 # offset 1, strides (6, 1)
    views['every_other_row'] = base[::2, 2:]             # offset 2, strides (12, 1)
    views['expanded'] = torch.tensor([1.0, -2.0, 3.0]).expand(2, 3)   # stride 0
    views['element'] = base[2, 3]                        # 0-d view at offset 15
    views['base'] = base                                 # shares the storage with the views
    for k, v in views.items():
        assert k == 'base' or not v.is_contiguous() or v.dim() == 0, k
    write('views', {'state_dict': views}, views)

    # pickle protocol 4 (FRAME, SHORT_BINUNICODE, MEMOIZE, STACK_GLOBAL) and nn.Parameters
    # (`_rebuild_parameter`) instead of detached tensors.
    p4 = tiny_state_dict(g)
    p4['param'] = torch.nn.Parameter(torch.randn(2, 2, generator=g))
    write('protocol4_params', {'state_dict': p4}, collections.OrderedDict(
        (k, v.detach()) for k, v in p4.items()), pickle_protocol=4)

    # A state dict with non-tensor values: must be refused, naming them.
    bad = tiny_state_dict(g)
    bad['step'] = 5
    bad['names'] = ['a', 'b']
    write('non_tensor', {'state_dict': bad})

    # Integer tensors other than int64 (refused: unsupported storage type).
    u8 = collections.OrderedDict([('mask', torch.tensor([1, 0, 1], dtype=torch.uint8))])
    write('uint8', u8)

    # `x` and `module.x`: the same name once mmcv strips the prefix (refused).
    write('duplicate', {'state_dict': collections.OrderedDict(
        [('fc.bias', torch.zeros(2)), ('module.fc.bias', torch.ones(2))])})

    # A TorchScript archive, not a checkpoint (refused).
    path = os.path.join(OUT, 'torchscript.pth')
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), path)
    print(f'{path}: {os.path.getsize(path)} bytes')

    # The legacy (torch < 1.6) non-zip format: refused with the fix.
    write('legacy', tiny_state_dict(g), _use_new_zipfile_serialization=False)

    # A big-endian archive (as torch writes on big-endian hosts): same file, byteorder `big`.
    src = os.path.join(OUT, 'bare.pth')
    dst = os.path.join(OUT, 'big_endian.pth')
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, 'w', zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith('/byteorder'):
                data = b'big'
            zout.writestr(info, data)
    print(f'{dst}: {os.path.getsize(dst)} bytes')

    # The same archive re-packed with deflate (torch never compresses; refused with the fix).
    dst = os.path.join(OUT, 'deflated.pth')
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, 'w', zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    print(f'{dst}: {os.path.getsize(dst)} bytes')


if __name__ == '__main__':
    main()
