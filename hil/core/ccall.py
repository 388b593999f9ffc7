"""Calling a C library's function by its address from compiled code.

Why: a DAQ card's library (libcomedi, NI-DAQmx's libnidaqmx) is loaded at run time
with ctypes, only when that backend is configured, and the tick must call it without
returning to Python. A ctypes function object handed to a numba function works, but
its type carries the object, so a loop that takes one is recompiled at every start
(never cached; measured here: a cache miss per process). These intrinsics take the
function's *address* as a plain ``int64`` instead: the loop compiles once and caches,
and the backend fills the address in at configure (``ctypes.cast(fn, c_void_p)``).
The same seam takes a test double: the address of a ``ctypes.CFUNCTYPE`` callback.

One intrinsic per C signature the backends use (named by what they call); every
integer argument is cast to the C width, every pointer passed as an address.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic

_I32 = ir.IntType(32)
_VOIDP = ir.IntType(8).as_pointer()
_F64 = ir.DoubleType()


def _int_args(context, builder, sig, args, start=0):
    """The integer arguments from ``start`` on, cast to int64 (LLVM values)."""
    return [context.cast(builder, v, t, types.int64)
            for v, t in zip(args[start:], sig.args[start:], strict=True)]


def _all_integers(*tys) -> bool:
    return all(isinstance(t, types.Integer) for t in tys)


@intrinsic
def ccall_comedi_data_write(typingctx, fn, dev, subdevice, chan, rng, aref, data):
    """``int comedi_data_write(comedi_t *it, unsigned subdevice, unsigned chan,
    unsigned range, unsigned aref, lsampl_t data)`` at address ``fn``."""
    if not _all_integers(fn, dev, subdevice, chan, rng, aref, data):
        return None
    sig = types.int32(fn, dev, subdevice, chan, rng, aref, data)

    def codegen(context, builder, signature, args):
        v = _int_args(context, builder, signature, args)
        fnty = ir.FunctionType(_I32, [_VOIDP, _I32, _I32, _I32, _I32, _I32])
        f = builder.inttoptr(v[0], fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(v[1], _VOIDP)]
                            + [builder.trunc(x, _I32) for x in v[2:]])

    return sig, codegen


@intrinsic
def ccall_daqmx_write_f64(typingctx, fn, task, n_samp, auto_start, timeout, layout, data,
                          written):
    """``int32 DAQmxWriteAnalogF64(TaskHandle task, int32 numSampsPerChan, bool32
    autoStart, float64 timeout, bool32 dataLayout, const float64 writeArray[], int32
    *sampsPerChanWritten, bool32 *reserved)`` at address ``fn`` (``reserved`` NULL);
    ``data`` and ``written`` are addresses."""
    if not (_all_integers(fn, task, n_samp, auto_start, layout, data, written)
            and isinstance(timeout, types.Float)):
        return None
    sig = types.int32(fn, task, n_samp, auto_start, timeout, layout, data, written)

    def codegen(context, builder, signature, args):
        ints = [context.cast(builder, args[i], signature.args[i], types.int64)
                for i in (0, 1, 2, 3, 5, 6, 7)]
        fn_, task_, n_, auto_, layout_, data_, written_ = ints
        tmo = context.cast(builder, args[4], signature.args[4], types.float64)
        fnty = ir.FunctionType(_I32, [_VOIDP, _I32, _I32, _F64, _I32, _VOIDP, _VOIDP,
                                      _VOIDP])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(task_, _VOIDP), builder.trunc(n_, _I32),
                                builder.trunc(auto_, _I32), tmo, builder.trunc(layout_, _I32),
                                builder.inttoptr(data_, _VOIDP),
                                builder.inttoptr(written_, _VOIDP),
                                ir.Constant(_VOIDP, None)])

    return sig, codegen


@intrinsic
def ccall_daqmx_wait_next_sample_clock(typingctx, fn, task, timeout, is_late):
    """``int32 DAQmxWaitForNextSampleClock(TaskHandle task, float64 timeout, bool32
    *isLate)`` at address ``fn``; ``is_late`` is an address."""
    if not (_all_integers(fn, task, is_late) and isinstance(timeout, types.Float)):
        return None
    sig = types.int32(fn, task, timeout, is_late)

    def codegen(context, builder, signature, args):
        fn_ = context.cast(builder, args[0], signature.args[0], types.int64)
        task_ = context.cast(builder, args[1], signature.args[1], types.int64)
        tmo = context.cast(builder, args[2], signature.args[2], types.float64)
        late_ = context.cast(builder, args[3], signature.args[3], types.int64)
        fnty = ir.FunctionType(_I32, [_VOIDP, _F64, _VOIDP])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(task_, _VOIDP), tmo,
                                builder.inttoptr(late_, _VOIDP)])

    return sig, codegen


_I64 = ir.IntType(64)


@intrinsic
def ccall_send(typingctx, fn, fd, buf, n, flags):
    """``ssize_t send(int sockfd, const void *buf, size_t len, int flags)`` at address
    ``fn`` (libc's; a SocketCAN raw socket takes one ``struct can_frame`` per call);
    ``buf`` is an address. Returns the bytes sent, or -1 (errno not read here)."""
    if not _all_integers(fn, fd, buf, n, flags):
        return None
    sig = types.int64(fn, fd, buf, n, flags)

    def codegen(context, builder, signature, args):
        fn_, fd_, buf_, n_, flags_ = _int_args(context, builder, signature, args)
        fnty = ir.FunctionType(_I64, [_I32, _VOIDP, _I64, _I32])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        return builder.call(f, [builder.trunc(fd_, _I32), builder.inttoptr(buf_, _VOIDP), n_,
                                builder.trunc(flags_, _I32)])

    return sig, codegen


@intrinsic
def ccall_comedi_data_read(typingctx, fn, dev, subdevice, chan, rng, aref, data):
    """``int comedi_data_read(comedi_t *it, unsigned int subdevice, unsigned int chan,
    unsigned int range, unsigned int aref, lsampl_t *data)`` at address ``fn``; ``data``
    is the address of one ``lsampl_t`` (an unsigned int). Returns 1 (one sample read) or
    -1 (comedi_errno() not read here)."""
    if not _all_integers(fn, dev, subdevice, chan, rng, aref, data):
        return None
    sig = types.int32(fn, dev, subdevice, chan, rng, aref, data)

    def codegen(context, builder, signature, args):
        v = _int_args(context, builder, signature, args)
        fnty = ir.FunctionType(_I32, [_VOIDP, _I32, _I32, _I32, _I32, _VOIDP])
        f = builder.inttoptr(v[0], fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(v[1], _VOIDP)]
                            + [builder.trunc(x, _I32) for x in v[2:6]]
                            + [builder.inttoptr(v[6], _VOIDP)])

    return sig, codegen


@intrinsic
def ccall_daqmx_read_f64(typingctx, fn, task, n_samp, timeout, fill_mode, data, array_size,
                         read):
    """``int32 DAQmxReadAnalogF64(TaskHandle taskHandle, int32 numSampsPerChan, float64
    timeout, bool32 fillMode, float64 readArray[], uInt32 arraySizeInSamps, int32
    *sampsPerChanRead, bool32 *reserved)`` at address ``fn`` (``reserved`` NULL); ``data``
    and ``read`` are addresses."""
    if not (_all_integers(fn, task, n_samp, fill_mode, data, array_size, read)
            and isinstance(timeout, types.Float)):
        return None
    sig = types.int32(fn, task, n_samp, timeout, fill_mode, data, array_size, read)

    def codegen(context, builder, signature, args):
        ints = [context.cast(builder, args[i], signature.args[i], types.int64)
                for i in (0, 1, 2, 4, 5, 6, 7)]
        fn_, task_, n_, fill_, data_, size_, read_ = ints
        tmo = context.cast(builder, args[3], signature.args[3], types.float64)
        fnty = ir.FunctionType(_I32, [_VOIDP, _I32, _F64, _I32, _VOIDP, _I32, _VOIDP,
                                      _VOIDP])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        return builder.call(f, [builder.inttoptr(task_, _VOIDP), builder.trunc(n_, _I32), tmo,
                                builder.trunc(fill_, _I32), builder.inttoptr(data_, _VOIDP),
                                builder.trunc(size_, _I32), builder.inttoptr(read_, _VOIDP),
                                ir.Constant(_VOIDP, None)])

    return sig, codegen
