# SPDX-License-Identifier: Apache-2.0
"""The cheap-copy virtual bus and the emulated devices' inline end of a channel."""

import threading
import uuid

import can
import canopen
import pytest

from tensegrity_hw.virtual_bus import open_bus, VirtualBus
from tensegrity_sim.emulated.bus import connect_devices


@pytest.fixture
def channel():
    return f'vb-{uuid.uuid4().hex[:8]}'


def _frame(i=0x181, data=b'\x01\x02\x03'):
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def test_open_bus_gives_the_cheap_bus_for_virtual_only(channel):
    bus = open_bus(interface='virtual', channel=channel, bitrate=1_000_000)
    try:
        assert type(bus) is VirtualBus
    finally:
        bus.shutdown()


def test_frames_pass_both_ways_with_upstream_and_each_receiver_gets_its_own_copy(channel):
    ours = open_bus(interface='virtual', channel=channel)
    up1 = can.Bus(interface='virtual', channel=channel)
    up2 = can.Bus(interface='virtual', channel=channel)
    try:
        sent = _frame()
        ours.send(sent)
        a, b = up1.recv(1.0), up2.recv(1.0)
        assert a is not None and b is not None
        for got in (a, b):
            assert (got.arbitration_id, bytes(got.data), got.dlc, got.is_extended_id,
                    got.is_error_frame, got.is_remote_frame, got.is_fd) == \
                (sent.arbitration_id, bytes(sent.data), sent.dlc, sent.is_extended_id,
                 sent.is_error_frame, sent.is_remote_frame, sent.is_fd)
        assert a.is_rx and a.channel == channel and a.timestamp > 0
        a.data[0] = 0xFF                      # a receiver that edits its frame ...
        assert b.data[0] == 1 and sent.data[0] == 1     # ... edits nobody else's
        assert ours.recv(0.05) is None        # not its own frames (receive_own_messages off)
        up1.send(_frame(0x201, b'\x07'))
        got = ours.recv(1.0)
        assert got is not None and got.arbitration_id == 0x201 and bytes(got.data) == b'\x07'
    finally:
        for bus in (ours, up1, up2):
            bus.shutdown()


def test_a_closed_cheap_bus_refuses_to_send(channel):
    bus = open_bus(interface='virtual', channel=channel)
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send(_frame())


def test_the_devices_handle_a_frame_before_send_returns_in_order_and_errors_stay_theirs(
        channel):
    network = connect_devices(channel)
    pc = open_bus(interface='virtual', channel=channel)
    seen = []
    threads = set()

    def on(can_id, data, timestamp):
        seen.append((can_id, bytes(data)))
        threads.add(threading.get_ident())
        if can_id == 0x666:
            raise RuntimeError('a device fault')
    for cob in (0x201, 0x80, 0x666):
        network.subscribe(cob, on)
    try:
        pc.send(_frame(0x201, b'\x01'))
        assert seen == [(0x201, b'\x01')]      # handled in send(), no notifier thread
        pc.send(_frame(0x80, b''))
        pc.send(can.Message(arbitration_id=0x80, is_error_frame=True, is_extended_id=False))
        pc.send(_frame(0x666, b''))            # the handler raises: logged, not the sender's
        pc.send(_frame(0x201, b'\x02'))
        assert seen == [(0x201, b'\x01'), (0x80, b''), (0x666, b''), (0x201, b'\x02')]
        assert threads == {threading.get_ident()}
        # what the devices send reaches the PC's queue as usual
        network.send_message(0x181, b'\x05\x06')
        got = pc.recv(1.0)
        assert got is not None and got.arbitration_id == 0x181 and bytes(got.data) == b'\x05\x06'
    finally:
        pc.shutdown()
        network.disconnect()


def test_a_sdo_round_trip_through_the_inline_end(channel):
    """A canopen client on the PC side talks to a LocalNode served inline."""
    od = canopen.ObjectDictionary()
    var = canopen.objectdictionary.ODVariable('value', 0x2000, 0)
    var.data_type = canopen.objectdictionary.UNSIGNED32
    var.access_type = 'rw'
    od.add_object(var)
    devices = connect_devices(channel)
    local = canopen.LocalNode(5, od)
    devices.add_node(local)
    pc = canopen.Network(bus=open_bus(interface='virtual', channel=channel))
    pc.connect()
    try:
        remote = pc.add_node(canopen.RemoteNode(5, od))
        remote.sdo['value'].raw = 123456
        assert local.get_data(0x2000, 0) == (123456).to_bytes(4, 'little')
        assert remote.sdo['value'].raw == 123456
    finally:
        pc.disconnect()
        devices.disconnect()
