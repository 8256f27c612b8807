"""Draw docs/hardware/wiring.png: the sensor on a Raspberry Pi header and on a USB-I2C bridge.

Straight wires: the sensor pins are listed in the order of the host's pins, so no wire crosses another;
an inset shows where the used pins sit on the Pi's 40-pin header. Regenerate with
`python docs/hardware/wiring.py` (needs matplotlib).
"""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Circle, FancyBboxPatch, Rectangle

RED, BLACK, BLUE, ORANGE, GREY = "#d62728", "#222222", "#1f77b4", "#ff7f0e", "#9a9a9a"
GOLD = "#c9a227"
SENSOR_PINS = ["VDD", "VDDIO", "CS", "SDA", "SCL", "GND", "SDO/SA0", "INT1"]
Y0, DY = 82, 8.0
PIN_Y = {n: Y0 - i * DY for i, n in enumerate(SENSOR_PINS)}

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(16, 8.2))
for ax in (ax1, ax2):
    ax.set_xlim(0, 100)
    ax.set_ylim(-4, 100)
    ax.axis("off")


def box(ax, x, y, w, h, title, color):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.8", fc=color, ec=BLACK, lw=1.5))
    ax.text(x + w / 2, y + h + 2.0, title, ha="center", va="bottom", fontsize=11, weight="bold")


def sensor(ax, x):
    top, bottom = PIN_Y["VDD"] + 4, PIN_Y["INT1"] - 4
    box(ax, x, bottom, 18, top - bottom, "IIS2ICLX or ISM330DHCX\n(breakout / DIL24 adapter)", "#eef5ff")
    for n, y in PIN_Y.items():
        ax.add_patch(Rectangle((x - 1.4, y - 1.2), 2.4, 2.4, fc=GOLD, ec=BLACK, zorder=3))
        ax.text(x + 2.0, y, n, va="center", fontsize=10.5, family="monospace")
    note = "SA0 to GND: 0x6A\nSA0 to 3V3: 0x6B\nINT1: not connected\n(the FIFO is polled)"
    ax.text(x + 9, bottom - 3, note, ha="center", va="top", fontsize=9)


def hwire(ax, x0, x1, y, color, label="", ls="-"):
    ax.plot([x0, x1], [y, y], color=color, lw=2.6, ls=ls, zorder=2, solid_capstyle="round")
    if label:
        ax.text((x0 + x1) / 2, y + 1.1, label, ha="center", va="bottom", fontsize=8.8, color=color)


def host_pins(ax, x, pins, title, color):
    """pins: [(label, sensor pin it faces)], drawn on the right edge of a host box."""
    ys = [PIN_Y[s] for _, s in pins]
    box(ax, x, min(ys) - 4, 22, max(ys) - min(ys) + 8, title, color)
    for label, s in pins:
        y = PIN_Y[s]
        ax.add_patch(Rectangle((x + 22 - 1.0, y - 1.2), 2.4, 2.4, fc=GOLD, ec=BLACK, zorder=3))
        ax.text(x + 22 - 2.0, y, label, ha="right", va="center", fontsize=10, family="monospace")
    return x + 23.4


SX = 72  # sensor box left edge (pin ends at SX - 1.4)
sensor(ax1, SX)
sensor(ax2, SX)

# ---- A: Raspberry Pi ------------------------------------------------------------------------------------
ax1.set_title("A. On a Raspberry Pi: /dev/i2c-1", fontsize=13, weight="bold", loc="left")
pi = [("pin 1  3V3", "VDDIO"), ("pin 3  GPIO2 SDA1", "SDA"), ("pin 5  GPIO3 SCL1", "SCL"),
      ("pin 6  GND", "GND"), ("pin 9  GND", "SDO/SA0")]
xe = host_pins(ax1, 14, pi, "Raspberry Pi header", "#eafbea")
bus = 52  # the 3V3 bus: VDD, VDDIO and CS (CS high = I2C mode, SPI off)
hwire(ax1, xe, SX - 1.4, PIN_Y["VDDIO"], RED, "3V3")
ax1.plot([bus, bus], [PIN_Y["VDD"], PIN_Y["CS"]], color=RED, lw=2.6, zorder=2)
for p in ("VDD", "CS"):
    hwire(ax1, bus, SX - 1.4, PIN_Y[p], RED)
    ax1.add_patch(Circle((bus, PIN_Y[p] if p != "VDD" else PIN_Y["VDDIO"]), 0.7, fc=RED, zorder=4))
ax1.text(bus + 1, PIN_Y["CS"] - 1.3, "CS high: I2C mode", fontsize=8.5, color=RED, va="top")
hwire(ax1, xe, SX - 1.4, PIN_Y["SDA"], BLUE, "SDA")
hwire(ax1, xe, SX - 1.4, PIN_Y["SCL"], ORANGE, "SCL")
hwire(ax1, xe, SX - 1.4, PIN_Y["GND"], BLACK, "GND")
hwire(ax1, xe, SX - 1.4, PIN_Y["SDO/SA0"], BLACK, "SA0 = 0 (address 0x6A)", ls="--")

# inset: where pins 1-10 are on the 40-pin header (pin 1 square, nearest the SD card end)
ix, iy = 2, -2
ax1.text(ix, iy + 24, "Header, pins 1-10 of 40\n(pin 1: square pad)", fontsize=9, weight="bold", va="bottom")
used = {1: RED, 3: BLUE, 5: ORANGE, 6: BLACK, 9: BLACK}
names = {1: "3V3", 2: "5V", 3: "SDA1", 4: "5V", 5: "SCL1", 6: "GND", 7: "", 8: "TXD", 9: "GND", 10: "RXD"}
for n in range(1, 11):
    col, row = (n - 1) % 2, (n - 1) // 2
    cx, cy = ix + 9 + col * 5, iy + 20 - row * 4.6
    fc = used.get(n, "white")
    shape = Rectangle((cx - 1.4, cy - 1.4), 2.8, 2.8, fc=fc, ec=BLACK) if n == 1 else \
        Circle((cx, cy), 1.4, fc=fc, ec=BLACK)
    ax1.add_patch(shape)
    ax1.text(cx, cy, str(n), ha="center", va="center", fontsize=6.5, color="white" if n in used else BLACK,
             weight="bold")
    tx = cx - 2.2 if col == 0 else cx + 2.2
    ax1.text(tx, cy, names[n], ha="right" if col == 0 else "left", va="center", fontsize=7.5,
             color=BLACK if n in used else GREY)
ax1.text(28, 18, "Pull-ups: the Pi has 1.8 kΩ to 3V3\non GPIO2/3 on the board: add none.\n"
         "/boot/firmware/config.txt:\n  dtparam=i2c_arm=on\n  dtparam=i2c_arm_baudrate=400000\n"
         "reboot; i2cdetect -y 1 shows 6a.", fontsize=9.3, va="top", family="monospace")

# ---- B: USB-I2C bridge ----------------------------------------------------------------------------------
ax2.set_title("B. On a USB-I2C bridge: /dev/i2c-N", fontsize=13, weight="bold", loc="left")
br = [("3V3", "VDDIO"), ("SDA", "SDA"), ("SCL", "SCL"), ("GND", "GND")]
xe2 = host_pins(ax2, 14, br, "USB-I2C bridge, 3.3 V\n(MCP2221A, CP2112)", "#fff4e6")
ax2.add_patch(Rectangle((8, PIN_Y["SCL"] - 3), 6, 6, fc=GREY, ec=BLACK))
ax2.text(7.5, PIN_Y["SCL"] - 5, "USB to\nthe host", fontsize=8.5, va="top")
hwire(ax2, xe2, SX - 1.4, PIN_Y["VDDIO"], RED, "3V3")
ax2.plot([bus, bus], [PIN_Y["VDD"], PIN_Y["CS"]], color=RED, lw=2.6, zorder=2)
for p in ("VDD", "CS"):
    hwire(ax2, bus, SX - 1.4, PIN_Y[p], RED)
ax2.add_patch(Circle((bus, PIN_Y["VDDIO"]), 0.7, fc=RED, zorder=4))
hwire(ax2, xe2, SX - 1.4, PIN_Y["SDA"], BLUE, "")
hwire(ax2, xe2, SX - 1.4, PIN_Y["SCL"], ORANGE, "")
hwire(ax2, xe2, SX - 1.4, PIN_Y["GND"], BLACK, "GND")
# SA0 tied to GND at the sensor
ax2.plot([SX - 6, SX - 6, SX - 1.4], [PIN_Y["GND"], PIN_Y["SDO/SA0"], PIN_Y["SDO/SA0"]], color=BLACK, lw=2.2,
         ls="--", zorder=2)
ax2.add_patch(Circle((SX - 6, PIN_Y["GND"]), 0.7, fc=BLACK, zorder=4))
ax2.text(SX - 7, PIN_Y["SDO/SA0"] - 1.0, "SA0 to GND:\n0x6A", fontsize=8.5, ha="right", va="top")


def pullup(ax, x, y_signal, color):
    """A resistor from the 3V3 line (VDDIO row) down to a signal line."""
    top = PIN_Y["VDDIO"]
    ax.add_patch(Circle((x, top), 0.6, fc=RED, zorder=4))
    ax.plot([x, x], [top, top - 3], color=RED, lw=1.6, zorder=2)
    ax.add_patch(Rectangle((x - 1.0, top - 3 - 6), 2.0, 6, fc="white", ec=BLACK, lw=1.4, zorder=3))
    ax.plot([x, x], [top - 9, y_signal], color=color, lw=1.6, zorder=2)
    ax.add_patch(Circle((x, y_signal), 0.6, fc=color, zorder=4))


pullup(ax2, 41, PIN_Y["SDA"], BLUE)
pullup(ax2, 46, PIN_Y["SCL"], ORANGE)
ax2.text(47.5, PIN_Y["CS"] + 2.5, "2.2 kΩ\npull-ups", ha="left", fontsize=8.5)
ax2.text(58, PIN_Y["SDA"] + 1.1, "SDA", fontsize=8.8, color=BLUE, ha="center")
ax2.text(58, PIN_Y["SCL"] + 1.1, "SCL", fontsize=8.8, color=ORANGE, ha="center")
ax2.text(2, 18, "Pull-ups to 3V3: 2.2 kΩ at 400 kHz, 4.7 kΩ at\n"
         "100 kHz, one set per bus (a breakout's own count:\nsets in parallel add up).\n"
         "The kernel driver (hid-mcp2221, hid-cp2112)\nadds an I2C adapter:\n"
         "  i2cdetect -l        # find N\n  i2cdetect -y N      # shows 6a\n"
         "  [sensor.bus] kind = \"i2c\", number = N", fontsize=9.3, va="top", family="monospace")

fig.suptitle("gatewayd sensor wiring: I2C at 3.3 V (keep SDA/SCL short, under ~30 cm, next to GND)",
             fontsize=14)
fig.tight_layout(rect=(0, 0, 1, 0.95))
fig.savefig(Path(__file__).with_name("wiring.png"), dpi=100)
