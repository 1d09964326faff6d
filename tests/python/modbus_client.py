#!/usr/bin/env python3
"""An independent Modbus TCP client (pymodbus) for the gateway's tests.

    modbus_client.py HOST PORT poll N          N reads of registers 0-23 at 10 Hz, a JSON line each
    modbus_client.py HOST PORT probe           exceptions of register map v1, one JSON object
    modbus_client.py HOST PORT command CMD SEQ [REPEAT]
                                               writes 100..107 (CMD, zeros, SEQ) REPEAT times with
                                               function 16, then reads 108; one JSON object
"""
import json
import sys
import time

from pymodbus.client import ModbusTcpClient


def exc(rr):
    return rr.exception_code if rr.isError() else None


def main():
    host, port, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    c = ModbusTcpClient(host, port=port, timeout=3, retries=0)
    if not c.connect():
        print(json.dumps({"error": "cannot connect"}))
        return 1
    if mode == "poll":
        for _ in range(int(sys.argv[4])):
            rr = c.read_holding_registers(0, count=24, device_id=1)
            if rr.isError():
                print(json.dumps({"exception": exc(rr)}), flush=True)
            else:
                print(json.dumps({"regs": rr.registers}), flush=True)
            time.sleep(0.1)
    elif mode == "probe":
        out = {
            "holding_0_24": exc(c.read_holding_registers(0, count=24, device_id=1)),
            "input_0_24": exc(c.read_input_registers(0, count=24, device_id=1)),
            "unit_255": exc(c.read_holding_registers(0, count=24, device_id=255)),
            "unit_7": exc(c.read_holding_registers(0, count=1, device_id=7)),
            "unmapped_24": exc(c.read_holding_registers(24, count=1, device_id=1)),
            "crossing_20_10": exc(c.read_holding_registers(20, count=10, device_id=1)),
            "input_100": exc(c.read_input_registers(100, count=1, device_id=1)),
            "command_block": exc(c.read_holding_registers(100, count=9, device_id=1)),
            "write_pose_block": exc(c.write_register(3, 7, device_id=1)),
            "write_command": exc(c.write_register(100, 2, device_id=1)),
            "write_result": exc(c.write_register(108, 0, device_id=1)),
        }
        print(json.dumps(out))
    elif mode == "command":
        cmd, seq = int(sys.argv[4]), int(sys.argv[5])
        repeat = int(sys.argv[6]) if len(sys.argv) > 6 else 1
        writes = [exc(c.write_registers(100, [cmd, 0, 0, 0, 0, 0, 0, seq], device_id=1))
                  for _ in range(repeat)]
        result = None
        for _ in range(100):
            rr = c.read_holding_registers(108, count=1, device_id=1)
            if rr.isError():
                result = {"exception": exc(rr)}
                break
            result = rr.registers[0]
            if result != 0xFFFE:
                break
            time.sleep(0.01)
        print(json.dumps({"writes": writes, "result": result}))
    c.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
