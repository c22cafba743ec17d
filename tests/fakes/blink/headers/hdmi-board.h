// Blink_C_wrapper.h: HDMI interface with a board argument (HDMI SDK 1.1.4.124)
#define BLINK_C_WRAPPER_API __declspec(dllexport)
extern "C" {
  BLINK_C_WRAPPER_API void Create_SDK();
  BLINK_C_WRAPPER_API void Delete_SDK();
  BLINK_C_WRAPPER_API int Write_image(int board, unsigned char* image_data, int is_8_bit);  // 1920 x 1152 x 1 or 3 bytes
  BLINK_C_WRAPPER_API int Load_lut(char* file_path);
  BLINK_C_WRAPPER_API float Get_SLMTemp();
  BLINK_C_WRAPPER_API int Get_Height();
  BLINK_C_WRAPPER_API int Get_Width();
  BLINK_C_WRAPPER_API int Get_Depth();
}
