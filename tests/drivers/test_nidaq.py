"""The ``nidaq`` backend against NI's own test double: the nidaqmx interpreter, autospecced.

NI's unit tests (nidaqmx-python, tests/unit/conftest.py) replace the layer under the
Python API, ``nidaqmx._base_interpreter.BaseInterpreter``, with
``create_autospec(BaseInterpreter)`` returned by a patched ``nidaqmx.utils.
_select_interpreter``: every Task, Device and WatchdogTask then talks to the double, and
a call the real interpreter does not have, or with the wrong arguments, fails. Here that
double checks what OUR backend asks of the card at configure, arm, safe and close.

The compiled path (``drivers.dac.device_io``) calls NI's C functions by address; the
doubles are ``ctypes.CFUNCTYPE`` callbacks whose addresses the backend's seam
(``drivers.dac.nidaq.c_function_addresses``) hands out in place of the library's.

The ``hardware`` tests run on a real card only when ``HIL_NIDAQ_DEVICE`` names one
(``HIL_NIDAQ_CHANNELS`` = "Dev1/ao0,Dev1/ao1,Dev1/ao2" to pick channels).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import os
import sys
from unittest import mock

import numpy as np
import pytest

from drivers.dac import registry, ring
from drivers.dac.analog_in import (
    AI_NIDAQ,
    AI_NONE,
    AIN_ERRORS,
    AIN_FN_READ,
    AIN_HANDLE,
    AIN_KIND,
    AIN_LAST_ERROR,
    analog_read,
)
from drivers.dac.base import (
    BackendConfigError,
    DacCapabilities,
    DriverStateError,
    LifecycleState,
)
from drivers.dac.device_io import (
    DIO_AUTO_START,
    DIO_CODE_MAX,
    DIO_ERRORS,
    DIO_FN_WAIT,
    DIO_FN_WRITE,
    DIO_HANDLE,
    DIO_KIND,
    DIO_LAST_ERROR,
    DIO_LATE,
    DIO_N_CH,
    DIO_PACE,
    DIO_WARNINGS,
    DIO_WRITES,
    ERR_DEVICE,
    IO_NIDAQ,
    IO_NONE,
    PACE_DEVICE,
    PACE_HOST,
    device_output,
    device_wait,
)
from drivers.dac.nidaq import TIMINGS, NidaqConfig, NidaqDac, NidaqError
from hil.core.config import ConfigError, load_config

nidaqmx = pytest.importorskip("nidaqmx")
from nidaqmx._base_interpreter import BaseInterpreter  # noqa: E402
from nidaqmx.constants import (  # noqa: E402
    AcquisitionType,
    Edge,
    OutputDataTransferCondition,
    RegenerationMode,
    TaskMode,
    TerminalConfiguration,
    VoltageUnits,
    WatchdogAOExpirState,
    WDTTaskAction,
)
from nidaqmx.errors import DaqError, DaqNotFoundError  # noqa: E402

S = LifecycleState
CAPS = DacCapabilities(channels=3, range_v=(0.0, 3.0), resolution_bits=16,
                       safe_codes=(1000, 2000, 3000))
SAFE_V = [CAPS.code_to_volts(c) for c in CAPS.safe_codes]
LIVE = np.array([50_000, 40_000, 30_000], np.int64)
CHANS = ("Dev1/ao0", "Dev1/ao1", "Dev1/ao2")
TASK = 0x5A5A0  # the TaskHandle the double hands out
WD_TASK = 0x77A0
FN = (0x1111, 0x2222)  # addresses the seam hands out when no C double is asked for
GROUP_BY_CHANNEL = 0
# nidaqmx's attribute ids, as its generated property code passes them to the interpreter
AO_TERM_CFG, AO_DATA_XFER_REQ_COND = 0x188E, 0x183C
WRITE_REGEN_MODE, BUF_OUTPUT_BUF_SIZE = 0x1453, 0x186D


def config(**kw) -> NidaqConfig:
    base = dataclasses.replace(NidaqConfig.shipped(), device="Dev1", channels=CHANS,
                               terminal_config="default", watchdog_s=0.0, dt_s=1e-4)
    return dataclasses.replace(base, **kw)


@pytest.fixture
def interpreter():
    """NI's double: an autospecced interpreter that every nidaqmx object selects."""
    interp = mock.create_autospec(BaseInterpreter, instance=True)
    interp.create_task.return_value = (ctypes.c_void_p(TASK), True)
    interp.get_task_attribute_string.return_value = "nidaq-test"  # the task's name
    # the channel object is named after the physical channel (nidaqmx's fallback)
    interp.internal_get_last_created_chan.side_effect = NotImplementedError
    interp.get_device_attribute_double_array.return_value = [-10.0, 10.0, -5.0, 5.0]
    interp.get_device_attribute_bool.return_value = True  # ao_samp_clk_supported
    interp.get_device_attribute_int32_array.return_value = [  # ao_samp_modes
        AcquisitionType.FINITE.value, AcquisitionType.CONTINUOUS.value,
        AcquisitionType.HW_TIMED_SINGLE_POINT.value]
    interp.write_analog_f64.return_value = 1
    interp.create_watchdog_timer_task_ex.return_value = (ctypes.c_void_p(WD_TASK), True)
    with mock.patch("nidaqmx.utils._select_interpreter", autospec=True) as select:
        select.return_value = interp
        yield interp


def c_seams(monkeypatch, addresses) -> list[int]:
    """NI's C library replaced where the backend calls it outside nidaqmx: the compiled
    path's addresses, and the late-errors-to-warnings setting (its task handles listed)."""
    from drivers.dac import nidaq

    late: list[int] = []
    monkeypatch.setattr(nidaq, "c_function_addresses", lambda: addresses)
    monkeypatch.setattr(nidaq, "c_late_errors_to_warnings", lambda h: late.append(h) or 0)
    return late


@pytest.fixture
def seam(monkeypatch) -> list[int]:
    """The C functions' addresses without NI's library (none on a test machine)."""
    return c_seams(monkeypatch, FN)


def make(**kw) -> NidaqDac:
    return NidaqDac(capabilities=CAPS, config=config(**kw), threaded=False)


def writes(interp) -> list[tuple]:
    """(n per channel, auto_start, timeout, layout, data) of every DAQmxWriteAnalogF64."""
    out = []
    for c in interp.write_analog_f64.call_args_list:
        task, n, auto, timeout, layout, data = c.args
        assert task.value == TASK
        out.append((n, auto, timeout, layout, np.array(data)))
    return out


def names(interp) -> list[str]:
    return [c[0] for c in interp.mock_calls]


# -- configure, per timing -----------------------------------------------------------
def test_hw_single_point_configures_a_sample_clock_at_the_loop_rate(interpreter, seam):
    d = make(timing="hw_single_point").configure()
    assert d.state is S.INACTIVE
    h = interpreter.create_task.return_value[0]
    assert [c.args for c in interpreter.create_ao_voltage_chan.call_args_list] == [
        (h, ch, "", 0.0, 3.0, VoltageUnits.VOLTS.value, "") for ch in CHANS]
    interpreter.cfg_samp_clk_timing.assert_called_once_with(
        h, 10_000.0, "", Edge.RISING.value, AcquisitionType.HW_TIMED_SINGLE_POINT.value, 1000)
    interpreter.task_control.assert_called_once_with(h, TaskMode.TASK_COMMIT.value)
    interpreter.set_write_attribute_int32.assert_not_called()  # no buffer, no regeneration
    assert seam == [TASK]  # a missed sample clock is the late flag, not a failed wait
    # the outputs at the safe volts before any timing: one on-demand write, auto-started
    (n, auto, timeout, layout, data), = writes(interpreter)
    assert (n, auto, layout) == (1, True, GROUP_BY_CHANNEL) and 0 < timeout <= 0.01
    np.testing.assert_allclose(data, SAFE_V)
    first_write = names(interpreter).index("write_analog_f64")
    assert first_write < names(interpreter).index("cfg_samp_clk_timing")
    # each channel's device was asked for its AO ranges and sample modes
    interpreter.get_device_attribute_double_array.assert_called_with("Dev1", 0x299B)
    assert d.host_pause_tolerance_s() == 0.0 and d.latency_s == 0.0
    w = d.device_io().words
    assert (w[DIO_KIND], w[DIO_PACE], w[DIO_AUTO_START], w[DIO_HANDLE]) == (
        IO_NIDAQ, PACE_DEVICE, 0, TASK)
    assert (w[DIO_FN_WRITE], w[DIO_FN_WAIT]) == FN
    assert (w[DIO_N_CH], w[DIO_CODE_MAX]) == (3, CAPS.code_max)
    interpreter.start_task.assert_not_called()
    d.arm()
    interpreter.start_task.assert_called_once_with(h)
    d.safe()  # the running task: at the next sample clock, not auto-started
    (n, auto, _, _, data) = writes(interpreter)[-1]
    assert (n, auto) == (1, False)
    np.testing.assert_allclose(data, SAFE_V)
    d.close()
    interpreter.stop_task.assert_called_once_with(h)
    interpreter.clear_task.assert_called_once_with(h)
    assert d.state is S.FINALIZED and d.device_io().words[DIO_KIND] == IO_NONE


def test_on_demand_has_no_timing_and_writes_start_the_task(interpreter, seam):
    d = make(timing="on_demand").configure()
    interpreter.cfg_samp_clk_timing.assert_not_called()
    interpreter.get_device_attribute_int32_array.assert_not_called()  # no clock to ask for
    assert seam == []
    w = d.device_io().words
    assert (w[DIO_PACE], w[DIO_AUTO_START], w[DIO_HANDLE]) == (PACE_HOST, 1, TASK)
    assert d.host_pause_tolerance_s() == 0.0
    n_before = len(writes(interpreter))
    assert n_before == 2  # configure's, and the base class's safe() after it
    # started at configure: no implicit start and stop per write (the device check's)
    interpreter.start_task.assert_called_once()
    d.arm()
    interpreter.start_task.assert_called_once()
    d.safe()
    d.safe()  # on demand every safe() writes, whatever the state
    assert [(n, auto) for n, auto, *_ in writes(interpreter)] == [(1, True)] * 4
    d.close()


def test_write_ahead_is_a_continuous_buffer_without_regeneration(interpreter, seam):
    n = 40
    d = make(timing="write_ahead", write_ahead_samples=n).configure()
    h = interpreter.create_task.return_value[0]
    interpreter.cfg_samp_clk_timing.assert_called_once_with(
        h, 10_000.0, "", Edge.RISING.value, AcquisitionType.CONTINUOUS.value, n)
    interpreter.set_write_attribute_int32.assert_called_once_with(
        h, WRITE_REGEN_MODE, RegenerationMode.DONT_ALLOW_REGENERATION.value)
    interpreter.set_buffer_attribute_uint32.assert_called_once_with(h, BUF_OUTPUT_BUF_SIZE, n)
    xfer = [c.args for c in interpreter.set_chan_attribute_int32.call_args_list
            if c.args[2] == AO_DATA_XFER_REQ_COND]
    assert xfer == [(h, ch, AO_DATA_XFER_REQ_COND,
                     OutputDataTransferCondition.ON_BOARD_MEMORY_EMPTY.value) for ch in CHANS]
    assert len(writes(interpreter)) == 1  # the on-demand safe write; no prefill yet
    assert seam == []
    assert d.host_pause_tolerance_s() == pytest.approx(n * 1e-4)
    assert d.latency_s == pytest.approx(n * 1e-4)
    assert d.counters()["latency_ms"] == pytest.approx(n * 1e-4 * 1e3)
    assert any("lag the loop by 4.0 ms" in line for line in d.arm_notes())
    w = d.device_io().words
    assert (w[DIO_PACE], w[DIO_AUTO_START]) == (PACE_HOST, 0)
    d.arm()
    assert interpreter.task_control.call_args_list[-2:] == [
        mock.call(h, TaskMode.TASK_UNRESERVE.value), mock.call(h, TaskMode.TASK_COMMIT.value)]
    prefill = writes(interpreter)[-1]
    assert prefill[:2] == (n, False) and prefill[4].shape == (3, n)
    np.testing.assert_allclose(prefill[4], np.repeat(np.array(SAFE_V)[:, None], n, axis=1))
    calls = names(interpreter)
    assert max(i for i, c in enumerate(calls) if c == "write_analog_f64") < calls.index(
        "start_task")  # the buffer is full before the card plays it
    d.safe()  # queued behind what was written ahead: once
    d.safe()
    assert [(k, auto) for k, auto, *_ in writes(interpreter)[2:]] == [(1, False)]
    d.arm()  # a re-arm stops, drops the old queue with its buffer, prefills, starts
    interpreter.stop_task.assert_called_once_with(h)
    calls = names(interpreter)
    assert calls.index("stop_task") < len(calls) - calls[::-1].index("task_control") - 1
    assert writes(interpreter)[-1][0] == n and interpreter.start_task.call_count == 2
    # the host stopped writing: the queue ran dry, and that is how the generation ends
    interpreter.stop_task.side_effect = DaqError("Generation stopped to prevent "
                                                 "regeneration of old samples.", -200290)
    d.close()
    assert d.last_error is None and d.counters()["ran_dry"] == 1
    interpreter.clear_task.assert_called_once_with(h)


def test_a_failing_stop_outside_write_ahead_is_recorded_at_close(interpreter, seam):
    d = make(timing="hw_single_point").configure().arm()
    interpreter.stop_task.side_effect = DaqError("The device was removed.", -201003)
    d.close()
    assert d.state is S.FINALIZED
    assert d.last_error == ("close: NidaqError: nidaq: Dev1: DAQmx error -201003: The device "
                            "was removed.")
    interpreter.clear_task.assert_called_once()  # released all the same


@pytest.mark.parametrize("terminal, member", [("RSE", TerminalConfiguration.RSE),
                                              ("differential", TerminalConfiguration.DIFF),
                                              ("pseudo-differential",
                                               TerminalConfiguration.PSEUDO_DIFF)])
def test_terminal_configuration_is_set_on_every_channel(interpreter, seam, terminal, member):
    make(terminal_config=terminal).configure().close()
    h = interpreter.create_task.return_value[0]
    term = [c.args for c in interpreter.set_chan_attribute_int32.call_args_list
            if c.args[2] == AO_TERM_CFG]
    assert term == [(h, ch, AO_TERM_CFG, member.value) for ch in CHANS]


def test_default_terminal_configuration_leaves_the_channel_alone(interpreter, seam):
    make(terminal_config="default").configure().close()
    assert not [c for c in interpreter.set_chan_attribute_int32.call_args_list
                if c.args[2] == AO_TERM_CFG]


# -- refusals and errors, one line each -------------------------------------------------
def test_a_channel_whose_device_lacks_the_range_is_refused_naming_it(interpreter, seam):
    ranges = {"Dev1": [-10.0, 10.0], "Dev2": [-1.0, 1.0, -0.2, 0.2]}
    interpreter.get_device_attribute_double_array.side_effect = lambda dev, attr: ranges[dev]
    d = make(channels=("Dev1/ao0", "Dev2/ao0", "Dev1/ao1"))
    with pytest.raises(BackendConfigError) as e:
        d.configure()
    msg = str(e.value)
    assert e.value.key == "dac.range_V" and "\n" not in msg
    assert "Dev2/ao0" in msg and "device Dev2" in msg and "[0, 3] V" in msg
    assert "[-1, 1], [-0.2, 0.2] V" in msg
    interpreter.create_task.assert_not_called()  # refused before a task takes a channel
    assert d.state is S.ERROR


def test_a_device_without_the_sample_mode_is_refused(interpreter, seam):
    interpreter.get_device_attribute_int32_array.return_value = [
        AcquisitionType.FINITE.value, AcquisitionType.CONTINUOUS.value]
    with pytest.raises(BackendConfigError, match="nidaq.timing.*Dev1/ao0.*no AO sample mode "
                       "HW_TIMED_SINGLE_POINT.*FINITE, CONTINUOUS"):
        make(timing="hw_single_point").configure()
    interpreter.get_device_attribute_bool.return_value = False  # software-timed AO only
    with pytest.raises(BackendConfigError, match="software timing only"):
        make(timing="write_ahead").configure()
    make(timing="on_demand").configure().close()  # what such a card can do


def test_a_daq_error_is_one_line_naming_channel_and_code(interpreter, seam):
    def add(task, ch, *args):
        if ch == "Dev1/ao1":
            raise DaqError("Requested value is not a supported value for this property.\n"
                           "Property: DAQmx_AO_Max\nChannel Name: Dev1/ao1", -200077,
                           task_name="nidaq-test")

    interpreter.create_ao_voltage_chan.side_effect = add
    d = make()
    with pytest.raises(NidaqError) as e:
        d.configure()
    assert str(e.value) == ("nidaq: Dev1/ao1: DAQmx error -200077: Requested value is not "
                            "a supported value for this property.")
    assert e.value.__cause__ is None and e.value.__suppress_context__
    interpreter.clear_task.assert_called_once()  # the channels are released again
    assert d.state is S.ERROR and d.device_io().words[DIO_KIND] == IO_NONE


def test_a_failed_late_errors_setting_is_one_line(interpreter, monkeypatch):
    from drivers.dac import nidaq

    c_seams(monkeypatch, FN)
    monkeypatch.setattr(nidaq, "c_late_errors_to_warnings", lambda h: -200452)
    with pytest.raises(NidaqError, match=r"^nidaq: Dev1: DAQmx error -200452: "
                       "DAQmxSetRealTimeConvLateErrorsToWarnings failed$"):
        make(timing="hw_single_point").configure()
    interpreter.clear_task.assert_called_once()


def test_a_daq_error_without_a_channel_takes_the_one_its_message_names(interpreter, seam):
    interpreter.task_control.side_effect = DaqError(
        "Specified route cannot be satisfied.\nDevice: Dev1\nPhysical Channel Name: Dev1/ao2",
        -89137)
    with pytest.raises(NidaqError, match=r"^nidaq: Dev1/ao2: DAQmx error -89137: Specified "
                       r"route cannot be satisfied\.$"):
        make().configure()


def test_safe_writes_the_safe_volts_and_never_raises(interpreter, seam):
    d = make(timing="on_demand").configure().arm()
    interpreter.write_analog_f64.side_effect = DaqError("The device was removed.\nmore", -201003)
    d.safe()  # never raises
    assert d.state is S.ERROR
    assert d.last_error.startswith("safe: NidaqError: nidaq: Dev1: DAQmx error -201003: "
                                   "The device was removed.") and "\n" not in d.last_error
    np.testing.assert_allclose(writes(interpreter)[-1][4], SAFE_V)
    assert d.out_buf[ring.H_ARMED] == 0  # the ring is safe whatever the card said
    interpreter.write_analog_f64.side_effect = None
    d.close()
    assert d.state is S.FINALIZED


def test_a_missing_driver_is_one_line(interpreter, seam):
    import nidaqmx.utils

    nidaqmx.utils._select_interpreter.side_effect = DaqNotFoundError(
        "Could not find an installation of NI-DAQmx. Please ensure that NI-DAQmx is installed "
        "on this machine or contact National Instruments for support.")
    d = make()
    with pytest.raises(NidaqError) as e:
        d.configure()
    assert str(e.value) == (
        "nidaq: the NI-DAQmx driver is not installed: Could not find an installation of "
        "NI-DAQmx. Please ensure that NI-DAQmx is installed on this machine or contact "
        "National Instruments for support; install NI-DAQmx for Linux from NI "
        "(ni.com/downloads)")
    assert "\n" not in str(e.value) and d.state is S.ERROR


@pytest.mark.skipif(ctypes.util.find_library("nidaqmx") is not None,
                    reason="NI-DAQmx is installed here: no missing driver to see")
def test_without_the_driver_on_this_machine_configure_says_so():
    """No double: nidaqmx's own library loader finds no libnidaqmx."""
    d = make()
    with pytest.raises(NidaqError, match=r"^nidaq: the NI-DAQmx driver is not installed: "
                       r"[^\n]*install NI-DAQmx for Linux from NI"):
        d.configure()


def test_a_missing_package_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)  # import nidaqmx -> ImportError
    d = make()
    with pytest.raises(NidaqError, match=r"^nidaq: the Python package nidaqmx is not "
                       r"installed .*pip install 'robobee-hil\[nidaq\]'$"):
        d.configure()
    cfg = load_config(overrides=['dac.backend="nidaq"'])
    with pytest.raises(BackendConfigError, match=r"'dac.backend'.*nidaqmx.*robobee-hil\[nidaq"):
        NidaqDac.check_config(cfg)


def test_check_config_refuses_what_the_backend_cannot_run():
    cls = registry.driver_class("nidaq")
    assert cls is NidaqDac and cls.name == "nidaq"
    assert cls.needs_voltage_path and cls.hardware and cls.sim_board is None
    cls.check_config(load_config(overrides=['dac.backend="nidaq"']))
    with pytest.raises(BackendConfigError, match="'nidaq.channels'.*3 channels"):
        cls.check_config(load_config(overrides=['nidaq.channels=["Dev1/ao0", "Dev1/ao1"]']))
    with pytest.raises(BackendConfigError, match="'nidaq.channels'.*twice"):
        cls.check_config(load_config(overrides=[
            'nidaq.channels=["Dev1/ao0", "Dev1/ao1", "Dev1/ao0"]']))
    with pytest.raises(BackendConfigError, match="'nidaq.channels'.*one physical channel"):
        cls.check_config(load_config(overrides=[
            'nidaq.channels=["Dev1/ao0:1", "Dev1/ao2", "Dev1/ao3"]']))
    with pytest.raises(BackendConfigError, match="'dac.backend'.*voltage path"):
        cls.check_config(load_config(overrides=['sim.actuators="wrench"']))


def test_from_config_reads_the_nidaq_table():
    cfg = load_config(overrides=['nidaq.timing="write_ahead"', "nidaq.write_ahead_samples=50",
                                 'nidaq.device="PXI1Slot2"'])
    d = NidaqDac.from_config(cfg, threaded=False)
    assert d.config == NidaqConfig.from_config(cfg)
    assert d.config.device == "PXI1Slot2" and d.config.timing == "write_ahead"
    assert d.host_pause_tolerance_s() == pytest.approx(50 * cfg["sim"]["dt_s"])
    assert d.capabilities == DacCapabilities.from_section(cfg["dac"])
    assert NidaqConfig.shipped() == NidaqConfig.from_config(load_config())
    assert d.device_io().words[DIO_KIND] == IO_NONE  # nothing before configure


# -- the watchdog ---------------------------------------------------------------------
def test_the_watchdog_is_armed_with_the_safe_volts_and_reset(interpreter, seam):
    d = make(watchdog_s=0.05).configure()
    interpreter.create_watchdog_timer_task_ex.assert_called_once_with("Dev1", "", 0.05)
    (wd, chans, states, types), = [c.args for c in
                                   interpreter.cfg_watchdog_ao_expir_states.call_args_list]
    assert wd.value == WD_TASK and chans == "Dev1/ao0:2"
    np.testing.assert_allclose(states, SAFE_V)
    assert list(types) == [WatchdogAOExpirState.VOLTAGE.value] * 3
    assert not any("watchdog" in line for line in d.arm_notes())
    d.arm()
    started = [c.args[0].value for c in interpreter.start_task.call_args_list]
    assert started == [TASK, WD_TASK]  # the output task first, as NI's examples
    assert d.kick() and d.kick()
    assert interpreter.control_watchdog_task.call_args_list == [
        mock.call(mock.ANY, WDTTaskAction.RESET_TIMER.value)] * 2
    c = d.counters()
    assert c["watchdog"] == "armed" and c["watchdog_kicks"] == 2
    interpreter.control_watchdog_task.side_effect = DaqError("Watchdog expired.", -200644)
    assert not d.kick()
    assert d.out_buf[ring.H_DRIVER_ERROR] & ERR_DEVICE  # the tick sees it: a cut-off
    assert "DAQmx error -200644" in d.last_error
    d.close()
    stopped = [c.args[0].value for c in interpreter.stop_task.call_args_list]
    assert stopped == [WD_TASK, TASK]
    assert {c.args[0].value for c in interpreter.clear_task.call_args_list} == {TASK, WD_TASK}


@pytest.mark.rt  # a thread of the backend, on the wall clock
def test_the_watchdog_thread_resets_it_while_the_backend_lives(interpreter, seam):
    import time

    d = NidaqDac(capabilities=CAPS, config=config(watchdog_s=0.02), threaded=True)
    d.configure().arm()
    deadline = time.monotonic() + 5.0
    while d.kicks < 3 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert d.kicks >= 3 and d.counters()["stall_ms"] > 0
    d.close()
    n = interpreter.control_watchdog_task.call_count
    time.sleep(0.03)
    assert interpreter.control_watchdog_task.call_count == n  # stopped with the backend


def test_a_device_without_a_watchdog_is_a_note_for_the_rig(interpreter, seam):
    interpreter.create_watchdog_timer_task_ex.side_effect = DaqError(
        "Watchdog timer is not supported by the device.", -200662)
    d = make(watchdog_s=0.05).configure()
    assert ("Dev1: no hardware watchdog: a dead host leaves the last value on the outputs"
            in d.arm_notes())
    assert d.counters()["watchdog"] == "none" and not d.kick()
    d.close()


def test_a_watchdog_without_analog_output_states_is_a_note_too(interpreter, seam):
    interpreter.cfg_watchdog_ao_expir_states.side_effect = DaqError(
        "Specified property is not supported by the device or is not applicable to the "
        "task.\nProperty: DAQmx_Watchdog_AO_ExpirState", -200452)
    d = make(watchdog_s=0.05).configure()
    (note,) = [line for line in d.arm_notes() if "watchdog" in line]
    assert note == ("Dev1: no hardware watchdog for analog output (DAQmx error -200452: "
                    "Specified property is not supported by the device or is not applicable "
                    "to the task.): a dead host leaves the last value on the outputs")
    assert [c.args[0].value for c in interpreter.clear_task.call_args_list] == [WD_TASK]
    d.arm()
    assert [c.args[0].value for c in interpreter.start_task.call_args_list] == [TASK]
    d.close()


def test_watchdog_off_is_a_note(interpreter, seam):
    d = make(watchdog_s=0.0).configure()
    assert d.arm_notes() == ["Dev1: watchdog not armed (nidaq.watchdog_s = 0): a dead host "
                             "leaves the last value on the outputs"]
    interpreter.create_watchdog_timer_task_ex.assert_not_called()
    assert d.counters()["watchdog"] == "off"
    d.close()


# -- the compiled path, through C doubles ------------------------------------------------
WRITE_F64 = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_int32, ctypes.c_uint32,
                             ctypes.c_double, ctypes.c_uint32, ctypes.POINTER(ctypes.c_double),
                             ctypes.POINTER(ctypes.c_int32), ctypes.c_void_p)
WAIT_CLOCK = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_double,
                              ctypes.POINTER(ctypes.c_uint32))


class CardDouble:
    """DAQmxWriteAnalogF64 and DAQmxWaitForNextSampleClock as C callbacks (a test tool)."""

    def __init__(self, n_ch: int = 3) -> None:
        self.n_ch = n_ch
        self.written: list[tuple] = []
        self.waits: list[tuple] = []
        self.code = 0  # what the next call returns (< 0 error, > 0 warning)
        self.late = 0
        self._write = WRITE_F64(self._on_write)
        self._wait = WAIT_CLOCK(self._on_wait)

    def _on_write(self, task, n, auto, timeout, layout, data, written, reserved):
        self.written.append((task or 0, n, auto, timeout, layout,
                             [data[i] for i in range(self.n_ch * n)], reserved))
        written[0] = n
        return self.code

    def _on_wait(self, task, timeout, is_late):
        self.waits.append((task or 0, timeout))
        is_late[0] = self.late
        return self.code

    @property
    def addresses(self) -> tuple[int, int]:
        return (ctypes.cast(self._write, ctypes.c_void_p).value,
                ctypes.cast(self._wait, ctypes.c_void_p).value)


@pytest.fixture
def card(monkeypatch):
    double = CardDouble()
    c_seams(monkeypatch, double.addresses)
    return double


@pytest.mark.parametrize("timing", TIMINGS)
def test_the_compiled_path_writes_volts_per_channel_to_the_task(interpreter, card, timing):
    d = make(timing=timing).configure()
    dev = d.device_io()
    device_output(dev, d.out_buf)  # disarmed: the safe codes
    d.arm()
    d.write(LIVE)
    device_output(dev, d.out_buf)
    auto = 1 if timing == "on_demand" else 0
    assert [w[:5] for w in card.written] == [(TASK, 1, auto, pytest.approx(0.01), 0)] * 2
    np.testing.assert_allclose(card.written[0][5], SAFE_V)
    np.testing.assert_allclose(card.written[1][5], [CAPS.code_to_volts(c) for c in LIVE])
    assert card.written[1][6] is None  # the reserved pointer is NULL
    d.safe()
    device_output(dev, d.out_buf)  # the disarmed ring: safe codes again
    np.testing.assert_allclose(card.written[-1][5], SAFE_V)
    assert dev.words[DIO_WRITES] == 3 and dev.words[DIO_ERRORS] == 0
    assert d.counters()["writes"] == 3
    d.close()


def test_the_compiled_wait_returns_the_cards_late_flag(interpreter, card):
    d = make(timing="hw_single_point").configure().arm()
    dev = d.device_io()
    assert device_wait(dev, d.out_buf) is False
    card.late = 1
    assert device_wait(dev, d.out_buf) is True
    assert card.waits == [(TASK, pytest.approx(0.01))] * 2
    assert dev.words[DIO_LATE] == 1 and d.counters()["late"] == 1
    assert d.out_buf[ring.H_DRIVER_ERROR] == 0
    d.close()


def test_a_failed_c_call_raises_err_device_in_the_ring(interpreter, card):
    d = make(timing="hw_single_point").configure().arm()
    dev = d.device_io()
    card.code = 200010  # a warning: counted, not an error
    device_output(dev, d.out_buf)
    assert dev.words[DIO_WARNINGS] == 1 and d.out_buf[ring.H_DRIVER_ERROR] == 0
    card.code = -200279
    device_output(dev, d.out_buf)
    assert d.out_buf[ring.H_DRIVER_ERROR] & ERR_DEVICE
    assert dev.words[DIO_LAST_ERROR] == -200279 and dev.words[DIO_ERRORS] == 1
    d.clear_fault()
    card.code = -200284
    assert device_wait(dev, d.out_buf) is True  # a failed wait counts as late
    assert d.out_buf[ring.H_DRIVER_ERROR] & ERR_DEVICE
    assert d.counters()["last_error"] == -200284
    d.close()


# -- the loopback input (hil-bench --io-loopback) -----------------------------------------
AI_TASK = 0xA1A10  # the TaskHandle the double hands out for the input's task
AI_CHAN = "Dev1/ai0"
AI_RESOLUTION, AI_RNG_HIGH, AI_RNG_LOW = 0x1765, 0x1815, 0x1816  # nidaqmx's attribute ids
AI_VOLTAGE_RNGS = 0x2990
READ_F64 = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_int32, ctypes.c_double,
                            ctypes.c_uint32, ctypes.POINTER(ctypes.c_double), ctypes.c_uint32,
                            ctypes.POINTER(ctypes.c_int32), ctypes.c_void_p)


class ReadDouble:
    """DAQmxReadAnalogF64 as a C callback: one sample of ``volts`` (a test tool)."""

    def __init__(self) -> None:
        self.reads: list[tuple] = []
        self.volts = 0.0
        self.code = 0
        self._fn = READ_F64(self._on_read)

    def _on_read(self, task, n, timeout, fill, data, size, read, reserved):
        self.reads.append((task or 0, n, timeout, fill, size, reserved))
        data[0] = self.volts
        read[0] = 1 if self.code >= 0 else 0
        return self.code

    @property
    def address(self) -> int:
        return ctypes.cast(self._fn, ctypes.c_void_p).value


@pytest.fixture
def adc(interpreter, monkeypatch):
    """The input's task from NI's double (its own handle, a 16-bit +-10 V channel) and
    DAQmxReadAnalogF64 from a C double at the backend's seam."""
    from drivers.dac import nidaq

    handles = iter([TASK, AI_TASK])
    interpreter.create_task.side_effect = lambda *a: (ctypes.c_void_p(next(handles)), True)
    attrs = {AI_RESOLUTION: 16.0, AI_RNG_HIGH: 10.0, AI_RNG_LOW: -10.0}
    interpreter.get_chan_attribute_double.side_effect = lambda task, ch, attr: attrs[attr]
    double = ReadDouble()
    monkeypatch.setattr(nidaq, "c_read_address", lambda: double.address)
    return double


def test_the_loopback_input_must_be_named_before_anything_opens():
    with pytest.raises(BackendConfigError) as e:
        NidaqDac.check_loopback_input(load_config())  # shipped: "", none
    assert e.value.key == "nidaq.loopback_input" and "\n" not in str(e.value)
    assert 'e.g. "Dev1/ai0"' in str(e.value)
    NidaqDac.check_loopback_input(load_config(overrides=['nidaq.loopback_input="Dev1/ai3"']))


def test_the_loopback_keys_are_read_and_checked():
    cfg = load_config(overrides=['nidaq.loopback_input="PXI1Slot2/ai1"',
                                 "nidaq.loopback_range_V=[-5.0, 5.0]",
                                 'nidaq.loopback_terminal_config="differential"'])
    c = NidaqConfig.from_config(cfg)
    assert (c.loopback_input, c.loopback_range_v, c.loopback_terminal_config) == (
        "PXI1Slot2/ai1", (-5.0, 5.0), "differential")
    for bad, key in (('nidaq.loopback_input="Dev1/ai0:1"', "nidaq.loopback_input"),
                     ("nidaq.loopback_range_V=[2.0, 1.0]", "nidaq.loopback_range_V"),
                     ('nidaq.loopback_terminal_config="floating"',
                      "nidaq.loopback_terminal_config")):
        # the schema refuses some at load (ConfigError), the backend the rest
        with pytest.raises((BackendConfigError, ConfigError)) as e:
            NidaqConfig.from_config(load_config(overrides=[bad]))
        assert e.value.key == key and "\n" not in str(e.value), bad


def test_no_loopback_input_named_is_none(interpreter, seam):
    d = make().configure()
    assert d.loopback_input() is None
    interpreter.create_ai_voltage_chan.assert_not_called()
    d.close()
    with pytest.raises(DriverStateError, match="needs a configured driver"):
        make(loopback_input=AI_CHAN).loopback_input()


@pytest.mark.parametrize("terminal, member", [("default", TerminalConfiguration.DEFAULT),
                                              ("RSE", TerminalConfiguration.RSE),
                                              ("differential", TerminalConfiguration.DIFF)])
def test_the_loopback_input_is_an_on_demand_task_of_its_own(interpreter, seam, adc, terminal,
                                                            member):
    d = make(timing="hw_single_point", loopback_input=AI_CHAN,
             loopback_terminal_config=terminal).configure()
    n_tasks = interpreter.create_task.call_count
    ai = d.loopback_input()
    assert interpreter.create_task.call_count == n_tasks + 1  # a second task
    (h, ch, name, term, lo, hi, units, scale), = [
        c.args for c in interpreter.create_ai_voltage_chan.call_args_list]
    assert (h.value, ch, name, term, lo, hi, units, scale) == (
        AI_TASK, AI_CHAN, "", member.value, -10.0, 10.0, VoltageUnits.VOLTS.value, "")
    interpreter.get_device_attribute_double_array.assert_any_call("Dev1", AI_VOLTAGE_RNGS)
    # no sample clock (on demand), started once so each read is one conversion
    assert all(c.args[0].value == TASK for c in interpreter.cfg_samp_clk_timing.call_args_list)
    assert [c.args[0].value for c in interpreter.start_task.call_args_list] == [AI_TASK]
    assert ai is d.loopback_input() and interpreter.create_task.call_count == n_tasks + 1
    w = ai.words
    assert (w[AIN_KIND], w[AIN_HANDLE], w[AIN_FN_READ]) == (AI_NIDAQ, AI_TASK, adc.address)
    assert list(ai.range_v) == [-10.0, 10.0] and ai.lsb_v[0] == pytest.approx(20.0 / 65536)
    adc.volts = 0.75
    assert analog_read(ai) == 0.75  # through DAQmxReadAnalogF64, by address
    assert adc.reads == [(AI_TASK, 1, pytest.approx(0.01), 0, 1, None)]
    adc.code = -200_279
    assert np.isnan(analog_read(ai))
    assert w[AIN_ERRORS] == 1 and w[AIN_LAST_ERROR] == -200_279
    d.close()  # the input's task first, then the output's
    assert [c.args[0].value for c in interpreter.stop_task.call_args_list] == [AI_TASK]
    assert [c.args[0].value for c in interpreter.clear_task.call_args_list] == [AI_TASK, TASK]
    assert w[AIN_KIND] == AI_NONE and np.isnan(analog_read(ai)) and len(adc.reads) == 2


def test_a_device_without_the_input_range_is_refused_naming_the_key(interpreter, seam, adc):
    ranges = {0x299B: [-10.0, 10.0], AI_VOLTAGE_RNGS: [-1.0, 1.0, -0.2, 0.2]}
    interpreter.get_device_attribute_double_array.side_effect = lambda dev, attr: ranges[attr]
    d = make(loopback_input=AI_CHAN).configure()
    with pytest.raises(BackendConfigError) as e:
        d.loopback_input()
    msg = str(e.value)
    assert e.value.key == "nidaq.loopback_range_V" and "\n" not in msg
    assert "Dev1/ai0: device Dev1 has no AI range containing [-10, 10] V" in msg
    assert "[-1, 1], [-0.2, 0.2] V" in msg
    interpreter.create_ai_voltage_chan.assert_not_called()
    assert d.state is S.INACTIVE
    d.close()


def test_a_daq_error_on_the_input_is_one_line_and_releases_its_task(interpreter, seam, adc):
    interpreter.create_ai_voltage_chan.side_effect = DaqError(
        "Physical channel specified does not exist on this device.\nmore", -200170)
    d = make(loopback_input="Dev1/ai9").configure()
    with pytest.raises(NidaqError) as e:
        d.loopback_input()
    assert str(e.value) == ("nidaq: Dev1/ai9: DAQmx error -200170: Physical channel "
                            "specified does not exist on this device.")
    assert [c.args[0].value for c in interpreter.clear_task.call_args_list] == [AI_TASK]
    assert d.ai_task is None and d.state is S.INACTIVE  # the outputs' task untouched
    d.close()


@pytest.mark.parametrize("timing, delay", [("hw_single_point", 1e-4), ("on_demand", 0.0),
                                           ("write_ahead", 20e-4)])
def test_the_output_delay_the_backend_predicts(timing, delay):
    d = make(timing=timing, write_ahead_samples=20)
    assert d.output_delay_s() == pytest.approx(delay)


# -- on a real card ---------------------------------------------------------------------
HW_DEVICE = os.environ.get("HIL_NIDAQ_DEVICE", "")
on_a_card = pytest.mark.skipif(
    not HW_DEVICE, reason="HIL_NIDAQ_DEVICE names no NI-DAQmx device (export "
    "HIL_NIDAQ_DEVICE=Dev1 to run these on a card; its AO0..2 are driven, 0..3 V)")


def hw_config(**kw) -> NidaqConfig:
    chans = os.environ.get("HIL_NIDAQ_CHANNELS", "")
    channels = tuple(c.strip() for c in chans.split(",")) if chans else tuple(
        f"{HW_DEVICE}/ao{i}" for i in range(3))
    return config(device=HW_DEVICE, channels=channels, **kw)


@pytest.mark.hardware
@pytest.mark.rt
@on_a_card
@pytest.mark.parametrize("timing", TIMINGS)
def test_on_the_card_configure_arm_write_safe_close(timing):
    caps = DacCapabilities()
    d = NidaqDac(caps, config=hw_config(timing=timing), threaded=False).configure()
    try:
        dev = d.device_io()
        assert dev.words[DIO_KIND] == IO_NIDAQ and dev.words[DIO_HANDLE] != 0
        d.arm()
        codes = np.array([caps.volts_to_code(v) for v in (0.5, 1.0, 1.5)], np.int64)
        for k in range(200):
            if timing == "hw_single_point":
                device_wait(dev, d.out_buf)
            d.write(codes, tick=k)
            device_output(dev, d.out_buf)
        d.safe()
        assert d.state is S.INACTIVE, d.last_error
        c = d.counters()
        assert c["errors"] == 0 and c["writes"] == 200, c
        assert d.out_buf[ring.H_DRIVER_ERROR] == 0
    finally:
        d.close()
    assert d.state is S.FINALIZED and d.last_error is None, d.last_error


@pytest.mark.hardware
@on_a_card
def test_on_the_card_the_watchdog_arms_or_says_it_cannot():
    d = NidaqDac(DacCapabilities(), config=hw_config(timing="on_demand", watchdog_s=0.05),
                 threaded=False).configure()
    try:
        if d.watchdog is None:
            assert any("no hardware watchdog" in line for line in d.arm_notes())
            pytest.skip(f"{HW_DEVICE} has no analog-output watchdog: {d.arm_notes()}")
        d.arm()
        for _ in range(5):
            assert d.kick(), d.last_error
        d.safe()
        assert d.state is S.INACTIVE, d.last_error
    finally:
        d.close()
    assert d.last_error is None, d.last_error


HW_INPUT = os.environ.get("HIL_NIDAQ_LOOPBACK_INPUT", "")
wired = pytest.mark.skipif(
    not (HW_DEVICE and HW_INPUT), reason="HIL_NIDAQ_DEVICE and HIL_NIDAQ_LOOPBACK_INPUT name "
    "no card and no input wired back from its left output (export HIL_NIDAQ_DEVICE=Dev1 "
    "HIL_NIDAQ_LOOPBACK_INPUT=Dev1/ai0 with Dev1/ao1 wired to Dev1/ai0)")


@pytest.mark.hardware
@on_a_card
@wired
def test_on_the_card_the_wired_input_reads_back_a_small_step():
    """1/64 of the output range above the safe code on the left output, read back on the
    wired input through the compiled path (an amplifier should be off, docs/lab.md)."""
    caps = DacCapabilities()
    d = NidaqDac(caps, config=hw_config(timing="on_demand", loopback_input=HW_INPUT),
                 threaded=False).configure()
    try:
        ai = d.loopback_input()
        dev = d.device_io()
        assert ai.words[AIN_KIND] == AI_NIDAQ and ai.words[AIN_HANDLE] != 0
        d.arm()
        step = (caps.code_max + 1) // 64
        got = []
        for k, dk in enumerate((0, step, 0)):
            codes = np.array(caps.safe_codes, np.int64)
            codes[1] += dk
            d.write(codes, tick=k)
            device_output(dev, d.out_buf)
            got.append(float(np.median([analog_read(ai) for _ in range(32)])))
        want = caps.code_to_volts(caps.safe_codes[1] + step) - caps.code_to_volts(
            caps.safe_codes[1])
        tol = 0.1 * want + 4 * ai.lsb_v[0]
        assert abs((got[1] - got[0]) - want) < tol, (got, want)
        assert abs(got[2] - got[0]) < tol, got
        assert ai.words[AIN_ERRORS] == 0, ai.words[AIN_LAST_ERROR]
        d.safe()
    finally:
        d.close()
    assert d.last_error is None, d.last_error
