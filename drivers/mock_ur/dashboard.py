"""The mock controller's dashboard server replies (the strings a UR controller sends).

Kept apart from `mock_ur` because it is a table of replies and their effects on the controller
state; `MockURController.dashboard_reply` calls it under the controller's lock.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sgdapp.drivers.mock_ur.controller import MockURController

POWER_OFF, IDLE, RUNNING = 3, 5, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 6
ROBOT_MODE_NAMES = {POWER_OFF: "POWER_OFF", IDLE: "IDLE", RUNNING: "RUNNING"}
SAFETY_MODE_NAMES = {SAFETY_NORMAL: "NORMAL", SAFETY_PROTECTIVE_STOP: "PROTECTIVE_STOP",
                     SAFETY_ROBOT_EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP"}


def dashboard_reply(c: MockURController, cmd: str) -> str:
    """Reply to one command line; the caller holds the controller's lock."""
    now = time.monotonic()
    lower = cmd.lower()
    if lower == "power on":
        if c.robot_mode == POWER_OFF:
            c._pending_mode = (now + c.config.power_on_delay, IDLE)
        return "Powering on"
    if lower == "power off":
        c.robot_mode = POWER_OFF
        c._pending_mode = None
        c._stop_program("power off")
        return "Powering off"
    if lower == "brake release":
        if c.robot_mode in (IDLE, POWER_OFF) or c._pending_mode:
            at = max(now, c._pending_mode[0] if c._pending_mode else now)
            c._pending_mode = (at + c.config.power_on_delay, RUNNING)
        return "Brake releasing"
    if lower == "play":
        if (c.loaded_urp is None or c.robot_mode != RUNNING
                or c.safety_mode != SAFETY_NORMAL):
            return "Failed to execute: play"
        return "Starting program"
    if lower == "stop":
        c._stop_program("dashboard stop")
        return "Stopped"
    if lower == "pause":
        c._stop_program("dashboard pause")
        return "Pausing program"
    if lower == "robotmode":
        return f"Robotmode: {ROBOT_MODE_NAMES.get(c.robot_mode, 'IDLE')}"
    if lower == "safetymode":
        return f"Safetymode: {SAFETY_MODE_NAMES.get(c.safety_mode, 'NORMAL')}"
    if lower == "safetystatus":
        return f"Safetystatus: {SAFETY_MODE_NAMES.get(c.safety_mode, 'NORMAL')}"
    if lower == "unlock protective stop":
        if c.safety_mode != SAFETY_PROTECTIVE_STOP:
            return "Protective stop releasing"
        if now - c._protective_since < c.config.protective_unlock_delay:
            return ("Cannot unlock protective stop until 5s after occurrence. "
                    "Always inspect cause of protective stop before unlocking")
        c.safety_mode = SAFETY_NORMAL
        return "Protective stop releasing"
    if lower == "close safety popup":
        return "closing safety popup"
    if lower == "close popup":
        return "closing popup"
    if lower == "running":
        return f"Program running: {'true' if c._program_playing else 'false'}"
    if lower == "programstate":
        name = c.program_name if c._program_playing else (c.loaded_urp or "<unnamed>")
        return f"{'PLAYING' if c._program_playing else 'STOPPED'} {name}"
    if lower == "polyscopeversion":
        return c.config.polyscope
    if lower == "get serial number":
        return c.config.serial_number
    if lower == "get robot model":
        return "UR5"
    if lower == "is in remote control":
        return "true" if c.config.remote_control else "false"
    if lower == "get loaded program":
        return f"Loaded program: {c.loaded_urp}" if c.loaded_urp else "No program loaded"
    if lower.startswith("load "):
        c.loaded_urp = cmd[5:].strip()
        return f"Loading program: {c.loaded_urp}"
    if lower == "restart safety":
        c.safety_mode = SAFETY_NORMAL
        c.robot_mode = POWER_OFF
        return "Restarting safety"
    if lower.startswith("addtolog "):
        return "Added log message"
    if lower.startswith("popup "):
        return "showing popup"
    if lower.startswith("setuserrole "):
        return "Setting user role: " + cmd[12:].strip()
    if lower == "isprogramsaved":
        return program_saved_reply(c.loaded_urp)
    return f"could not understand: '{cmd}'"


def program_saved_reply(loaded: str | None) -> str:
    """`isProgramSaved`: capitalised, because ur_rtde's DashboardClient (1.6) looks for "True".

    A program loaded from a file is saved; with none loaded the controller holds an unsaved
    `<unnamed>` one.
    """
    return f"True {loaded}" if loaded else "False <unnamed>"
